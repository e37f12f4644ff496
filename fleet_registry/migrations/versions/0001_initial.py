"""Initial schema: vehicles, libraries, activations, artifacts, prior requests, API keys.

Timestamps are plain DateTime(timezone=True) here, as the models' UTCDateTime stores them.

Revision ID: 0001
Revises: (none)
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "api_keys",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("secret_sha256", sa.String(length=64), nullable=False),
        sa.Column("scopes", sa.JSON(none_as_null=True), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_keys")),
    )
    op.create_table(
        "libraries",
        sa.Column("version", sa.String(length=64), nullable=False),
        sa.Column("preset", sa.String(length=200), nullable=False),
        sa.Column("config_digest", sa.String(length=200), nullable=False),
        sa.Column("manifest", sa.JSON(none_as_null=True), nullable=False),
        sa.Column("metrics", sa.JSON(none_as_null=True), nullable=False),
        sa.Column("descriptors", sa.JSON(none_as_null=True), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("version", name=op.f("pk_libraries")),
    )
    with op.batch_alter_table("libraries", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_libraries_created_at"), ["created_at"], unique=False)

    op.create_table(
        "vehicles",
        sa.Column("id", sa.String(length=64), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("mass_scale", sa.Float(), nullable=True),
        sa.Column("tire_friction", sa.Float(), nullable=True),
        sa.Column("spring_scale", sa.Float(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "(mass_scale IS NULL AND tire_friction IS NULL AND spring_scale IS NULL) OR "
            "(mass_scale IS NOT NULL AND tire_friction IS NOT NULL AND spring_scale IS NOT NULL)",
            name=op.f("ck_vehicles_configuration_complete"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_vehicles")),
    )
    op.create_table(
        "library_activations",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("library_version", sa.String(length=64), nullable=False),
        sa.Column("previous_id", sa.Integer(), nullable=True),
        sa.Column("action", sa.String(length=16), nullable=False),
        sa.Column("actor", sa.String(length=200), nullable=True),
        sa.Column("activated_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("action IN ('activate', 'rollback')", name=op.f("ck_library_activations_action")),
        sa.ForeignKeyConstraint(
            ["library_version"],
            ["libraries.version"],
            name=op.f("fk_library_activations_library_version_libraries"),
        ),
        sa.ForeignKeyConstraint(
            ["previous_id"],
            ["library_activations.id"],
            name=op.f("fk_library_activations_previous_id_library_activations"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_library_activations")),
    )
    op.create_table(
        "library_artifacts",
        sa.Column("library_version", sa.String(length=64), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("bytes", sa.BigInteger(), nullable=False),
        sa.ForeignKeyConstraint(
            ["library_version"],
            ["libraries.version"],
            name=op.f("fk_library_artifacts_library_version_libraries"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("library_version", "name", name=op.f("pk_library_artifacts")),
    )
    with op.batch_alter_table("library_artifacts", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_library_artifacts_sha256"), ["sha256"], unique=False)

    op.create_table(
        "prior_requests",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("api_key_id", sa.String(length=32), nullable=True),
        sa.Column("requested_by", sa.String(length=200), nullable=True),
        sa.Column("vehicle_id", sa.String(length=64), nullable=True),
        sa.Column("library_version", sa.String(length=64), nullable=False),
        sa.Column("conditional", sa.Boolean(), nullable=False),
        sa.Column("configuration", sa.JSON(none_as_null=True), nullable=True),
        sa.Column("descriptor_ids", sa.JSON(none_as_null=True), nullable=False),
        sa.Column("swd", sa.JSON(none_as_null=True), nullable=False),
        sa.Column("weights", sa.JSON(none_as_null=True), nullable=False),
        sa.Column("retained", sa.JSON(none_as_null=True), nullable=False),
        sa.Column("alpha_prior", sa.JSON(none_as_null=True), nullable=False),
        sa.Column("latency_ms", sa.Float(), nullable=False),
        sa.Column("warnings", sa.JSON(none_as_null=True), nullable=False),
        sa.Column("ood", sa.Boolean(), nullable=False),
        sa.ForeignKeyConstraint(
            ["api_key_id"], ["api_keys.id"], name=op.f("fk_prior_requests_api_key_id_api_keys")
        ),
        sa.ForeignKeyConstraint(
            ["library_version"],
            ["libraries.version"],
            name=op.f("fk_prior_requests_library_version_libraries"),
        ),
        sa.ForeignKeyConstraint(
            ["vehicle_id"], ["vehicles.id"], name=op.f("fk_prior_requests_vehicle_id_vehicles")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_prior_requests")),
    )
    with op.batch_alter_table("prior_requests", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_prior_requests_created_at"), ["created_at"], unique=False)
        batch_op.create_index("ix_prior_requests_vehicle_created", ["vehicle_id", "created_at"], unique=False)

    op.create_table(
        "active_library",
        sa.Column("id", sa.Integer(), autoincrement=False, nullable=False),
        sa.Column("activation_id", sa.Integer(), nullable=False),
        sa.CheckConstraint("id = 1", name=op.f("ck_active_library_singleton")),
        sa.ForeignKeyConstraint(
            ["activation_id"],
            ["library_activations.id"],
            name=op.f("fk_active_library_activation_id_library_activations"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_active_library")),
    )


def downgrade() -> None:
    op.drop_table("active_library")
    with op.batch_alter_table("prior_requests", schema=None) as batch_op:
        batch_op.drop_index("ix_prior_requests_vehicle_created")
        batch_op.drop_index(batch_op.f("ix_prior_requests_created_at"))

    op.drop_table("prior_requests")
    with op.batch_alter_table("library_artifacts", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_library_artifacts_sha256"))

    op.drop_table("library_artifacts")
    op.drop_table("library_activations")
    op.drop_table("vehicles")
    with op.batch_alter_table("libraries", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_libraries_created_at"))

    op.drop_table("libraries")
    op.drop_table("api_keys")
