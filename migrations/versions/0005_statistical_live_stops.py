"""a live test's statistical decided stop keeps its confidence

``lab_streams.stop_confidence``: set when a campaign that allows statistical bounds stopped
the stream on a statistical bound (V̄ from the data); the stream's record is then estimated
at that confidence.  Existing streams have none.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-25 06:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | Sequence[str] | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("lab_streams", schema=None) as batch_op:
        batch_op.add_column(sa.Column("stop_confidence", sa.Float(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("lab_streams", schema=None) as batch_op:
        batch_op.drop_column("stop_confidence")
