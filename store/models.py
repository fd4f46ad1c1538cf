"""The data model of DESIGN.md §4, as typed SQLAlchemy 2.0 classes.

Large arrays never live here: rows name blobs by content hash (``store.blobs``). JSON columns
hold small structured values whose shape is validated where they are written
(``store.payloads``). Enumerations are stored as their string values so the database stays
readable from ``psql`` and ``sqlite3``.
"""

from __future__ import annotations

import datetime as dt
from typing import Any, Optional

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    Column,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Index,
    String,
    Table,
    Text,
    TypeDecorator,
    UniqueConstraint,
    text,
)
from sqlalchemy.ext.hybrid import hybrid_property
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from werkzeug.security import check_password_hash, generate_password_hash

from store.enums import (
    ActionType,
    AnnotationAction,
    Backend,
    CheckpointStatus,
    EpisodeStatus,
    GarmentCategory,
    LeaseStatus,
    Role,
    RoundPolicy,
    RoundStatus,
    SkipReason,
    Split,
)


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """Aware UTC datetimes in Python, naive UTC in the database, identical on SQLite and
    PostgreSQL, so comparisons in SQL (``expires_at > :now``) mean the same on both."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given; FoldLoop stores aware UTC datetimes only")
        return value.astimezone(dt.timezone.utc).replace(tzinfo=None)

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        return None if value is None else value.replace(tzinfo=dt.timezone.utc)


def _enum(enum_class: type) -> Enum:
    """A string column limited to the enum's values (a CHECK constraint, not a native type,
    so adding a value is a plain migration on both databases)."""
    return Enum(
        enum_class,
        native_enum=False,
        values_callable=lambda members: [member.value for member in members],
        length=32,
        validate_strings=True,
        create_constraint=True,
        name=enum_class.__name__.lower(),
    )


class Base(DeclarativeBase):
    type_annotation_map = {dt.datetime: UTCDateTime(), dict[str, Any]: JSON, list[Any]: JSON}


class User(Base):
    __tablename__ = "users"

    id: Mapped[int] = mapped_column(primary_key=True)
    username: Mapped[str] = mapped_column(String(64), unique=True)
    password_hash: Mapped[str] = mapped_column(String(256))
    role: Mapped[Role] = mapped_column(_enum(Role))
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    # raised at logout, at a new password, and when the account is disabled or enabled: session
    # cookies carry the version they were issued with, so a cookie copied before any of these
    # stops working after it (app.security, store.accounts)
    session_version: Mapped[int] = mapped_column(default=0)

    def set_password(self, password: str) -> None:
        if len(password) < 8:
            raise ValueError("a password needs at least 8 characters")
        from store.config import load_settings

        self.password_hash = generate_password_hash(password, method=load_settings().password_hash_method)

    def check_password(self, password: str) -> bool:
        return check_password_hash(self.password_hash, password)


class LoginThrottle(Base):
    """Wrong passwords for one account from one address, for the login rate limit
    (app.security): how many in a row, and when that pair may try again. Counted in the
    database so that every web process sees the same count, one row per (account, address)."""

    __tablename__ = "login_throttles"

    username: Mapped[str] = mapped_column(String(64), primary_key=True)
    address: Mapped[str] = mapped_column(String(64), primary_key=True)
    failures: Mapped[int] = mapped_column(default=0)
    last_failure_at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    next_try_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class CredentialEpoch(Base):
    """One row, one number: raised in the transaction of every change that takes an API token
    or an account's standing away (a token revoked, an account disabled or enabled). A web
    process keeps the tokens it has checked with the epoch it checked them at, and reads the
    epoch with the ping it sends as it takes a connection (``store.db``), so a token is looked
    up again only after such a change, which every process then sees at its next request."""

    __tablename__ = "credential_epoch"

    id: Mapped[int] = mapped_column(primary_key=True)
    value: Mapped[int] = mapped_column(BigInteger, default=0)


class ApiToken(Base):
    """A bearer token for workers and scripts. Only its sha256 is stored; ``prefix`` lets a
    person recognise it in listings."""

    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(64))
    prefix: Mapped[str] = mapped_column(String(16))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    last_used_at: Mapped[Optional[dt.datetime]]
    revoked_at: Mapped[Optional[dt.datetime]]

    # joined: every token lookup authenticates a user, so load it in the same query
    user: Mapped[User] = relationship(lazy="joined")


class Garment(Base):
    __tablename__ = "garments"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    category: Mapped[GarmentCategory] = mapped_column(_enum(GarmentCategory))
    split: Mapped[Split] = mapped_column(_enum(Split))
    width_m: Mapped[float]
    length_m: Mapped[float]
    material: Mapped[str] = mapped_column(String(128), default="")
    # for the simulator: the template parameters that rebuild this garment's mesh
    template_params: Mapped[Optional[dict[str, Any]]]


round_garments = Table(
    "round_garments",
    Base.metadata,
    Column("round_id", ForeignKey("collection_rounds.id", ondelete="CASCADE"), primary_key=True),
    Column("garment_id", ForeignKey("garments.id"), primary_key=True),
)


class CollectionRound(Base):
    __tablename__ = "collection_rounds"
    __table_args__ = (
        CheckConstraint("exploration_rate >= 0 AND exploration_rate <= 1", name="exploration_rate_unit"),
        CheckConstraint("target_episodes > 0", name="target_episodes_positive"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(128))
    category: Mapped[GarmentCategory] = mapped_column(_enum(GarmentCategory))
    target_episodes: Mapped[int]
    # who acts: UFONet from a checkpoint, or the simulator's scripted expert (demonstrations)
    policy: Mapped[RoundPolicy] = mapped_column(_enum(RoundPolicy), default=RoundPolicy.checkpoint)
    # None means "latest published for the category"; a version pins it (checkpoint policy only)
    pinned_checkpoint_version: Mapped[Optional[int]]
    exploration_rate: Mapped[float] = mapped_column(Float, default=0.05)
    backend: Mapped[Backend] = mapped_column(_enum(Backend))
    status: Mapped[RoundStatus] = mapped_column(_enum(RoundStatus), default=RoundStatus.pending)
    created_by_id: Mapped[Optional[int]] = mapped_column(ForeignKey("users.id"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[Optional[dt.datetime]]
    finished_at: Mapped[Optional[dt.datetime]]

    # selectin: a round page always lists its garments, and there are few
    garments: Mapped[list[Garment]] = relationship(secondary=round_garments, lazy="selectin")
    episodes: Mapped[list[Episode]] = relationship(back_populates="round", order_by="Episode.index")


class Episode(Base):
    __tablename__ = "episodes"
    __table_args__ = (
        UniqueConstraint("round_id", "index"),
        Index("ix_episodes_claim", "round_id", "status", "index"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    round_id: Mapped[int] = mapped_column(ForeignKey("collection_rounds.id", ondelete="CASCADE"))
    index: Mapped[int]
    garment_id: Mapped[int] = mapped_column(ForeignKey("garments.id"))
    worker_id: Mapped[Optional[str]] = mapped_column(String(128))
    checkpoint_version: Mapped[Optional[int]]
    # how the initial state is made, e.g. {"kind": "random_lift", "height": 0.7}
    init_recipe: Mapped[dict[str, Any]] = mapped_column(default=dict)
    seed: Mapped[int]
    # the cloth grid step (m) the simulator ran with when the worker overrode it (--sim-spacing),
    # recorded at the claim: rebuilding the garment for a sample needs the same mesh; None: its own
    sim_spacing: Mapped[Optional[float]]
    status: Mapped[EpisodeStatus] = mapped_column(_enum(EpisodeStatus), default=EpisodeStatus.pending)
    success: Mapped[Optional[bool]]
    final_coverage: Mapped[Optional[float]]
    final_iou: Mapped[Optional[float]]
    steps: Mapped[int] = mapped_column(default=0)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    claimed_at: Mapped[Optional[dt.datetime]]
    finished_at: Mapped[Optional[dt.datetime]]

    round: Mapped[CollectionRound] = relationship(back_populates="episodes")
    garment: Mapped[Garment] = relationship(lazy="joined")
    samples: Mapped[list[Sample]] = relationship(back_populates="episode", order_by="Sample.step")


class Sample(Base):
    """One step of an episode: what was seen, predicted and done, and how much annotation it
    still needs. ``leases_live`` and ``annotations_done`` are kept on the row (not counted
    from other tables) so leasing is a single guarded UPDATE that PostgreSQL re-checks on the
    row it locks."""

    __tablename__ = "samples"
    __table_args__ = (
        UniqueConstraint("episode_id", "step"),
        CheckConstraint("leases_live >= 0", name="leases_live_nonnegative"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"))
    step: Mapped[int]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    # observation arrays by name ("xyz", "rgb", "image", "depth", "mask", ...) -> blob sha256
    blobs: Mapped[dict[str, Any]] = mapped_column(default=dict)
    # camera intrinsics (3x3) and camera-to-world extrinsics (4x4), nested lists
    camera: Mapped[Optional[dict[str, Any]]]
    # the model's full prediction (policy.types.Prediction.to_dict()); None for demonstrations
    prediction: Mapped[Optional[dict[str, Any]]]
    checkpoint_version: Mapped[Optional[int]]
    action_type: Mapped[Optional[ActionType]] = mapped_column(_enum(ActionType))
    # executed points in the world frame, [[x, y, z], ...]
    action_points: Mapped[Optional[list[Any]]]
    exploratory: Mapped[bool] = mapped_column(default=False)
    fallback: Mapped[Optional[str]] = mapped_column(String(32))
    metrics_before: Mapped[Optional[dict[str, Any]]]
    metrics_after: Mapped[Optional[dict[str, Any]]]
    # higher = the model was less sure (small R_CA margin or high class entropy); queue order
    uncertainty: Mapped[float] = mapped_column(default=0.0)
    annotations_needed: Mapped[int] = mapped_column(default=1)
    annotations_done: Mapped[int] = mapped_column(default=0)
    leases_live: Mapped[int] = mapped_column(default=0)
    is_gold: Mapped[bool] = mapped_column(default=False)
    gold_annotation_id: Mapped[Optional[int]] = mapped_column(
        ForeignKey("annotations.id", use_alter=True, name="fk_samples_gold_annotation")
    )

    episode: Mapped[Episode] = relationship(back_populates="samples")

    @hybrid_property
    def is_open(self) -> bool:
        """Still needs answers: the one definition of the annotation backlog (gold samples are
        exams, counted apart by ``store.leasing.backlog``)."""
        return self.annotations_done < self.annotations_needed

    @hybrid_property
    def has_room(self) -> bool:
        """Open, and not every answer it still needs is already being given under a live lease."""
        return self.annotations_done + self.leases_live < self.annotations_needed


# the annotation queue walks the open samples in one of these orders
Index("ix_samples_open_newest", Sample.created_at, Sample.id, sqlite_where=Sample.is_open, postgresql_where=Sample.is_open)
Index("ix_samples_open_uncertain", Sample.uncertainty, Sample.id, sqlite_where=Sample.is_open,
      postgresql_where=Sample.is_open)


class Lease(Base):
    """A sample handed to one annotator until ``expires_at``. Only the token's sha256 is kept."""

    __tablename__ = "leases"
    __table_args__ = (
        # one live lease per annotator and sample, even with two browser tabs racing
        Index(
            "uq_leases_live_per_user",
            "sample_id",
            "user_id",
            unique=True,
            sqlite_where=text("status = 'live'"),
            postgresql_where=text("status = 'live'"),
        ),
        Index("ix_leases_expiry", "status", "expires_at"),
        # a retried lease request (its reply was lost) finds the lease it was granted
        Index("uq_leases_user_key", "user_id", "idempotency_key", unique=True),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    sample_id: Mapped[int] = mapped_column(ForeignKey("samples.id", ondelete="CASCADE"))
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id"), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    status: Mapped[LeaseStatus] = mapped_column(_enum(LeaseStatus), default=LeaseStatus.live)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[dt.datetime]
    closed_at: Mapped[Optional[dt.datetime]]
    idempotency_key: Mapped[Optional[str]] = mapped_column(String(128))


class Annotation(Base):
    """Append-only: an edit is a new row whose ``supersedes_id`` names the row it replaces."""

    __tablename__ = "annotations"
    __table_args__ = (
        UniqueConstraint("user_id", "idempotency_key"),
        # "has this annotator answered this sample?" is asked for every queue candidate
        Index("ix_annotations_sample_user", "sample_id", "user_id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    sample_id: Mapped[int] = mapped_column(ForeignKey("samples.id", ondelete="CASCADE"))
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id"), index=True)
    lease_id: Mapped[Optional[int]] = mapped_column(ForeignKey("leases.id"))
    action: Mapped[AnnotationAction] = mapped_column(_enum(AnnotationAction))
    invalid_reason: Mapped[Optional[str]] = mapped_column(Text)
    # world-frame points, [[x, y, z], ...]: 2 for fling, 4 for fold1/fold2 (see store.payloads)
    action_points: Mapped[list[Any]] = mapped_column(default=list)
    # [{"first": {...pair}, "second": {...pair}, "swapped": bool, "label": str, "source": str}]
    comparisons: Mapped[list[Any]] = mapped_column(default=list)
    best_vs_all: Mapped[Optional[bool]]
    seconds_spent: Mapped[Optional[float]]
    idempotency_key: Mapped[str] = mapped_column(String(128))
    supersedes_id: Mapped[Optional[int]] = mapped_column(ForeignKey("annotations.id"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    user: Mapped[User] = relationship(lazy="joined")


class Skip(Base):
    """An annotator gave a sample back unanswered, and why (``store.skips``): it goes to the
    back of their queue for a while, and operators see the reasons."""

    __tablename__ = "skips"
    __table_args__ = (Index("ix_skips_sample_user", "sample_id", "user_id", "created_at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    sample_id: Mapped[int] = mapped_column(ForeignKey("samples.id", ondelete="CASCADE"))
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id"))
    lease_id: Mapped[Optional[int]] = mapped_column(ForeignKey("leases.id"))
    reason: Mapped[SkipReason] = mapped_column(_enum(SkipReason))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Checkpoint(Base):
    __tablename__ = "checkpoints"

    id: Mapped[int] = mapped_column(primary_key=True)
    version: Mapped[int] = mapped_column(unique=True)
    category: Mapped[GarmentCategory] = mapped_column(_enum(GarmentCategory))
    parent_version: Mapped[Optional[int]]
    blob_hash: Mapped[str] = mapped_column(String(64))
    blob_size: Mapped[int]
    config_name: Mapped[str] = mapped_column(String(32))
    # demonstrations, annotations up to which id, steps, ...
    training_summary: Mapped[dict[str, Any]] = mapped_column(default=dict)
    validation_metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[CheckpointStatus] = mapped_column(
        _enum(CheckpointStatus), default=CheckpointStatus.candidate
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    published_at: Mapped[Optional[dt.datetime]]


class CurrentCheckpoint(Base):
    """The one pointer per garment category that says which published checkpoint workers load.
    A primary key on the category makes "exactly one current" a database fact."""

    __tablename__ = "current_checkpoints"

    category: Mapped[GarmentCategory] = mapped_column(_enum(GarmentCategory), primary_key=True)
    checkpoint_id: Mapped[int] = mapped_column(ForeignKey("checkpoints.id"))
    since: Mapped[dt.datetime] = mapped_column(default=utcnow)

    # joined: the pointer is only ever read to get at the checkpoint
    checkpoint: Mapped[Checkpoint] = relationship(lazy="joined")


class WorkerHeartbeat(Base):
    __tablename__ = "worker_heartbeats"

    worker_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    hostname: Mapped[str] = mapped_column(String(256), default="")
    pid: Mapped[Optional[int]]
    backend: Mapped[Optional[Backend]] = mapped_column(_enum(Backend))
    state: Mapped[str] = mapped_column(String(32), default="idle")
    episode_id: Mapped[Optional[int]] = mapped_column(ForeignKey("episodes.id", ondelete="SET NULL"))
    step: Mapped[Optional[int]]  # the step of that episode in flight
    checkpoint_version: Mapped[Optional[int]]
    # what the operator should know, e.g. a checkpoint that failed to load ("" when all is well)
    message: Mapped[str] = mapped_column(String(256), default="")
    last_seen: Mapped[dt.datetime] = mapped_column(default=utcnow)


class AuditEvent(Base):
    __tablename__ = "audit_events"

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    user_id: Mapped[Optional[int]] = mapped_column(ForeignKey("users.id"))
    actor: Mapped[str] = mapped_column(String(128))
    action: Mapped[str] = mapped_column(String(64))
    object_type: Mapped[str] = mapped_column(String(64))
    object_id: Mapped[Optional[str]] = mapped_column(String(64))
    details: Mapped[dict[str, Any]] = mapped_column(default=dict)
