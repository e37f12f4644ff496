"""A vehicle's platform (issue 35): vehicles and prior_requests gain a nullable ``platform`` column, the
platform a vehicle was registered as or a prior's log named (e.g. "trailer"); older rows keep NULL, the
fleet's own kind.

Revision ID: 0004
Revises: 0003
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

TABLES = ("vehicles", "prior_requests")
LENGTH = 64  # fleet_registry.models.VEHICLE_ID_LEN: a platform is named as a vehicle id is


def upgrade() -> None:
    for table in TABLES:
        with op.batch_alter_table(table) as batch:  # batch: SQLite alters by copying the table
            batch.add_column(sa.Column("platform", sa.String(LENGTH), nullable=True))


def downgrade() -> None:
    for table in reversed(TABLES):
        with op.batch_alter_table(table) as batch:
            batch.drop_column("platform")
