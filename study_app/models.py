"""Database tables (SQLAlchemy).  The schema is created by Alembic migrations
(``study_app/migrations``), never by ``create_all``.

One row per answer: ``answers`` holds one row per answered trial (unique per
trial and per client submission id), and its values are in ``rank_values``
(one row per ranked position) or ``likert_values`` (one row per statement).
The exact layout of every trial shown is in ``trials`` and ``trial_items``.
"""
from __future__ import annotations

from datetime import datetime

from sqlalchemy import (BigInteger, Boolean, DateTime, Float, ForeignKey, Integer,
                        String, Text, UniqueConstraint, Index, false)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column


class Base(DeclarativeBase):
    pass


class Setting(Base):
    """Key/value settings shared by every server process (secret key, admin hash)."""

    __tablename__ = "settings"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class Participant(Base):
    __tablename__ = "participants"
    __table_args__ = (
        UniqueConstraint("study", "seq", name="uq_participants_study_seq"),
        UniqueConstraint("study", "external_id", name="uq_participants_study_external"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study: Mapped[str] = mapped_column(String(40), index=True)
    seq: Mapped[int] = mapped_column(Integer)
    public_id: Mapped[str] = mapped_column(String(64), unique=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    status: Mapped[str] = mapped_column(String(16), default="in_progress")
    started_at: Mapped[datetime] = mapped_column(DateTime)
    completed_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    last_seen_at: Mapped[datetime] = mapped_column(DateTime)
    demographics_done: Mapped[bool] = mapped_column(Boolean, default=False)
    age: Mapped[int | None] = mapped_column(Integer, nullable=True)
    gender: Mapped[str | None] = mapped_column(String(32), nullable=True)
    progress: Mapped[int] = mapped_column(Integer, default=0)
    n_trials: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(BigInteger)
    latin_row: Mapped[int] = mapped_column(Integer)
    external_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    prolific_pid: Mapped[str | None] = mapped_column(String(128), nullable=True)
    prolific_study_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    prolific_session_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    worker_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    assignment_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    hit_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    user_agent: Mapped[str | None] = mapped_column(String(256), nullable=True)
    completion_code: Mapped[str | None] = mapped_column(String(32), nullable=True)
    attention_passed: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    retest_tau: Mapped[float | None] = mapped_column(Float, nullable=True)
    flags: Mapped[str] = mapped_column(String(128), default="")
    excluded_reason: Mapped[str] = mapped_column(String(256), default="")
    #: the recruiter's per-session value at the first enrolment (Prolific
    #: SESSION_ID, MTurk assignmentId, or the study's ``session_param``): a
    #: resume from another browser must bring the same one
    recruiter_session: Mapped[str | None] = mapped_column(String(128), nullable=True)
    #: refused answers (409, 404) in the current window, for the per-token limit
    refusals: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    refusals_since: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    #: an admin's walk through the study (``?pilot=1``): kept out of exports
    #: and analyses unless asked for
    pilot: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    #: the between-subject condition the participant was assigned (None: the study has none)
    condition: Mapped[str | None] = mapped_column(String(32), nullable=True)
    #: the design version the participant took (``study_versions``)
    study_version: Mapped[int] = mapped_column(Integer, default=1, server_default="1")


class StudyVersion(Base):
    """One design version of a study: its digest, design (the data package's
    ``design``), the parts the digest covers and the texts, all JSON."""

    __tablename__ = "study_versions"
    __table_args__ = (UniqueConstraint("study", "version", name="uq_study_versions_study_version"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study: Mapped[str] = mapped_column(String(40))
    version: Mapped[int] = mapped_column(Integer)
    digest: Mapped[str] = mapped_column(String(64))
    design: Mapped[str] = mapped_column(Text)
    parts: Mapped[str] = mapped_column(Text)
    texts: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(DateTime)


class Trial(Base):
    """One page of the protocol as shown to one participant, in order ``idx``."""

    __tablename__ = "trials"
    __table_args__ = (UniqueConstraint("participant_id", "idx", name="uq_trials_participant_idx"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id", ondelete="CASCADE"))
    idx: Mapped[int] = mapped_column(Integer)
    kind: Mapped[str] = mapped_column(String(16))
    number: Mapped[int] = mapped_column(Integer)
    identity: Mapped[str | None] = mapped_column(String(64), nullable=True)
    method: Mapped[str | None] = mapped_column(String(16), nullable=True)
    repeat_of: Mapped[int | None] = mapped_column(Integer, nullable=True)
    attention: Mapped[bool] = mapped_column(Boolean, default=False)


class TrialItem(Base):
    """An image at a position of a trial (position 0 = the reference face)."""

    __tablename__ = "trial_items"
    __table_args__ = (UniqueConstraint("trial_id", "position", name="uq_items_trial_position"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"))
    position: Mapped[int] = mapped_column(Integer)
    image_id: Mapped[str] = mapped_column(String(64))
    identity: Mapped[str] = mapped_column(String(64))
    method: Mapped[str] = mapped_column(String(16))


class Answer(Base):
    """The answer to one trial: unique per trial and per client submission id."""

    __tablename__ = "answers"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"), unique=True)
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True)
    submission_id: Mapped[str] = mapped_column(String(64), unique=True)
    rt_ms: Mapped[int] = mapped_column(Integer)
    received_at: Mapped[datetime] = mapped_column(DateTime)


class RankValue(Base):
    __tablename__ = "rank_values"
    __table_args__ = (UniqueConstraint("answer_id", "position", name="uq_rank_answer_position"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    answer_id: Mapped[int] = mapped_column(ForeignKey("answers.id", ondelete="CASCADE"))
    position: Mapped[int] = mapped_column(Integer)
    rank: Mapped[int] = mapped_column(Integer)


class LikertValue(Base):
    __tablename__ = "likert_values"
    __table_args__ = (UniqueConstraint("answer_id", "statement", name="uq_likert_answer_statement"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    answer_id: Mapped[int] = mapped_column(ForeignKey("answers.id", ondelete="CASCADE"))
    statement: Mapped[str] = mapped_column(String(32))
    score: Mapped[int] = mapped_column(Integer)


class PairwiseValue(Base):
    """The choice of a pairwise trial (study_app/pairwise.py): position 1 (left),
    2 (right) or 0 (no difference); the methods are the trial's items."""

    __tablename__ = "pairwise_values"
    __table_args__ = (UniqueConstraint("answer_id", name="uq_pairwise_values_answer"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    answer_id: Mapped[int] = mapped_column(ForeignKey("answers.id", ondelete="CASCADE"))
    chosen_position: Mapped[int] = mapped_column(Integer)


class PairwiseSlot(Base):
    """The next asap slot of a study: which pair of the current batch comes next."""

    __tablename__ = "pairwise_slots"
    study: Mapped[str] = mapped_column(String(40), primary_key=True)
    next: Mapped[int] = mapped_column(Integer)


class LoginFailure(Base):
    """Failed admin logins, for the rate limit (shared by all server processes)."""

    __tablename__ = "login_failures"
    __table_args__ = (Index("ix_login_failures_addr_at", "address", "at"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    address: Mapped[str] = mapped_column(String(64))
    at: Mapped[datetime] = mapped_column(DateTime)


class ParticipantToken(Base):
    """A further credential of a participant: one per resume from a new client.

    The first token's hash stays in ``participants.token_hash``, so that
    browser is never locked out when the same recruiter id enrols again
    elsewhere; every resume adds a row here (shown on the admin pages)."""

    __tablename__ = "participant_tokens"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(DateTime)
    user_agent: Mapped[str | None] = mapped_column(String(256), nullable=True)


class Enrolment(Base):
    """When and from which client address a participant was enrolled (or
    resumed), for the per-address enrolment limit; old rows are pruned."""

    __tablename__ = "enrolments"
    __table_args__ = (Index("ix_enrolments_addr_at", "address", "at"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    address: Mapped[str] = mapped_column(String(64))
    at: Mapped[datetime] = mapped_column(DateTime)


class EnrolRefusal(Base):
    """An enrolment with a participant's recruiter id that got no token: another
    session's value (or none), or a second session under ``repeat_visits =
    "refuse"``.  Shown on the admin pages: a refusal of a real person's session
    is how an id taken by someone else first shows up."""

    __tablename__ = "enrol_refusals"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True)
    at: Mapped[datetime] = mapped_column(DateTime)
    reason: Mapped[str] = mapped_column(String(32))
    recruiter_session: Mapped[str | None] = mapped_column(String(128), nullable=True)
    user_agent: Mapped[str | None] = mapped_column(String(256), nullable=True)


participants = Participant.__table__
enrol_refusals = EnrolRefusal.__table__
participant_tokens = ParticipantToken.__table__
enrolments = Enrolment.__table__
trials = Trial.__table__
trial_items = TrialItem.__table__
answers = Answer.__table__
rank_values = RankValue.__table__
likert_values = LikertValue.__table__
pairwise_values = PairwiseValue.__table__
settings = Setting.__table__
login_failures = LoginFailure.__table__
study_versions = StudyVersion.__table__
