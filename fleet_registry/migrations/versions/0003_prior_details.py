"""What the fleet console shows of a prior: its OOD score and threshold, its request phases and its
window embeddings in the library's first two PCA coordinates (prior_requests gains four nullable
columns; older rows keep NULL, which the API reports as unknown).

Revision ID: 0003
Revises: 0002
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

COLUMNS = (
    ("ood_score", sa.Float()),
    ("ood_threshold", sa.Float()),
    ("phases_ms", sa.JSON(none_as_null=True)),
    ("latent", sa.JSON(none_as_null=True)),
)


def upgrade() -> None:
    with op.batch_alter_table("prior_requests") as batch:  # batch: SQLite alters by copying the table
        for name, kind in COLUMNS:
            batch.add_column(sa.Column(name, kind, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("prior_requests") as batch:
        for name, _ in reversed(COLUMNS):
            batch.drop_column(name)
