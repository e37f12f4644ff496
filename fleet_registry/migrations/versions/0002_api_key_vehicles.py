"""Vehicle keys bound to the vehicles they act for: api_key_vehicles.

Existing vehicle keys start with no binding (none is inferred from their prior history, which a key
could fill with any vehicle's id before this revision): bind them with ``vertiakd keys bind``.

Revision ID: 0002
Revises: 0001
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "api_key_vehicles",
        sa.Column("api_key_id", sa.String(length=32), nullable=False),
        sa.Column("vehicle_id", sa.String(length=64), nullable=False),
        sa.ForeignKeyConstraint(
            ["api_key_id"],
            ["api_keys.id"],
            name=op.f("fk_api_key_vehicles_api_key_id_api_keys"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["vehicle_id"],
            ["vehicles.id"],
            name=op.f("fk_api_key_vehicles_vehicle_id_vehicles"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("api_key_id", "vehicle_id", name=op.f("pk_api_key_vehicles")),
    )


def downgrade() -> None:
    op.drop_table("api_key_vehicles")
