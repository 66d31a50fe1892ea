"""live test streams from labs

``lab_streams``: one row per live test a lab streams (ccert.schemas.lab_stream), with the stop
rule and its reason and the deterministic bound at every completed period;
``lab_stream_batches``: its sample batches, stored once by (stream, seq).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-22 13:22:04.407301
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "lab_streams",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("stream_id", sa.String(length=128), nullable=False),
        sa.Column("campaign_id", sa.Integer(), nullable=False),
        sa.Column("controller_id", sa.Integer(), nullable=False),
        sa.Column("actor", sa.String(length=200), nullable=False),
        sa.Column(
            "request",
            sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), "postgresql"),
            nullable=False,
        ),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("next_seq", sa.Integer(), nullable=False),
        sa.Column("samples", sa.Integer(), nullable=False),
        sa.Column("stop_rule", sa.String(length=16), nullable=True),
        sa.Column("stop_reason", sa.Text(), nullable=True),
        sa.Column("stop_samples", sa.Integer(), nullable=True),
        sa.Column(
            "bounds",
            sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), "postgresql"),
            nullable=False,
        ),
        sa.Column("test_record_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["campaign_id"],
            ["campaigns.id"],
            name=op.f("fk_lab_streams_campaign_id_campaigns"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["controller_id"],
            ["controllers.id"],
            name=op.f("fk_lab_streams_controller_id_controllers"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["test_record_id"],
            ["test_records.id"],
            name=op.f("fk_lab_streams_test_record_id_test_records"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_lab_streams")),
        sa.UniqueConstraint("stream_id", name=op.f("uq_lab_streams_stream_id")),
    )
    with op.batch_alter_table("lab_streams", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_lab_streams_campaign_id"), ["campaign_id"], unique=False
        )
        batch_op.create_index(
            batch_op.f("ix_lab_streams_controller_id"), ["controller_id"], unique=False
        )

    op.create_table(
        "lab_stream_batches",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("stream_pk", sa.Integer(), nullable=False),
        sa.Column("seq", sa.Integer(), nullable=False),
        sa.Column("start", sa.Integer(), nullable=False),
        sa.Column("samples", sa.Integer(), nullable=False),
        sa.Column("channels", sa.Integer(), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["stream_pk"],
            ["lab_streams.id"],
            name=op.f("fk_lab_stream_batches_stream_pk_lab_streams"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_lab_stream_batches")),
        sa.UniqueConstraint("stream_pk", "seq", name="uq_lab_stream_batches_seq"),
    )
    with op.batch_alter_table("lab_stream_batches", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_lab_stream_batches_stream_pk"), ["stream_pk"], unique=False
        )


def downgrade() -> None:
    with op.batch_alter_table("lab_stream_batches", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_lab_stream_batches_stream_pk"))

    op.drop_table("lab_stream_batches")
    with op.batch_alter_table("lab_streams", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_lab_streams_controller_id"))
        batch_op.drop_index(batch_op.f("ix_lab_streams_campaign_id"))

    op.drop_table("lab_streams")
