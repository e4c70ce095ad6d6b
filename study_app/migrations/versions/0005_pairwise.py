"""pairwise-comparison answers and the asap slot counter (issue #34)

Revision ID: 0005
Revises: 0003

Only ``down_revision`` depends on the chain: re-chain it onto the revision
before it (it touches no table of another revision).
"""
from typing import Sequence, Union

from alembic import op
import sqlalchemy as sa


revision: str = '0005'
down_revision: Union[str, Sequence[str], None] = '0004'
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    op.create_table('pairwise_values',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('answer_id', sa.Integer(), nullable=False),
    sa.Column('chosen_position', sa.Integer(), nullable=False),
    sa.ForeignKeyConstraint(['answer_id'], ['answers.id'], ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id'),
    sa.UniqueConstraint('answer_id', name='uq_pairwise_values_answer')
    )
    op.create_table('pairwise_slots',
    sa.Column('study', sa.String(length=40), nullable=False),
    sa.Column('next', sa.Integer(), nullable=False),
    sa.PrimaryKeyConstraint('study')
    )


def downgrade() -> None:
    op.drop_table('pairwise_slots')
    op.drop_table('pairwise_values')
