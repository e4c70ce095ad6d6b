"""resume bound to the recruiter's session, refused enrolments, per-token refusals

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-23

"""
from typing import Sequence, Union

from alembic import op
import sqlalchemy as sa


revision: str = '0003'
down_revision: Union[str, Sequence[str], None] = '0002'
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    with op.batch_alter_table('participants', schema=None) as batch_op:
        batch_op.add_column(sa.Column('recruiter_session', sa.String(length=128), nullable=True))
        batch_op.add_column(sa.Column('refusals', sa.Integer(), server_default='0',
                                      nullable=False))
        batch_op.add_column(sa.Column('refusals_since', sa.DateTime(), nullable=True))
    op.create_table('enrol_refusals',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('participant_id', sa.Integer(), nullable=False),
    sa.Column('at', sa.DateTime(), nullable=False),
    sa.Column('reason', sa.String(length=32), nullable=False),
    sa.Column('recruiter_session', sa.String(length=128), nullable=True),
    sa.Column('user_agent', sa.String(length=256), nullable=True),
    sa.ForeignKeyConstraint(['participant_id'], ['participants.id'], ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id')
    )
    with op.batch_alter_table('enrol_refusals', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_enrol_refusals_participant_id'),
                              ['participant_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('enrol_refusals', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_enrol_refusals_participant_id'))
    op.drop_table('enrol_refusals')
    with op.batch_alter_table('participants', schema=None) as batch_op:
        batch_op.drop_column('refusals_since')
        batch_op.drop_column('refusals')
        batch_op.drop_column('recruiter_session')
