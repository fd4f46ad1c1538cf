"""Users and API tokens. Passwords are hashed on the model; tokens are shown once and stored
as their sha256, so a leaked database does not leak working credentials."""

from __future__ import annotations

import datetime as dt
import functools
import re
import secrets
import threading
from dataclasses import dataclass

from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from werkzeug.security import check_password_hash, generate_password_hash

from store import audit
from store.blobs import sha256_hex
from store.config import load_settings
from store.db import Database
from store.enums import Role
from store.errors import Conflict, InvalidInput, NotFound
from store.models import ApiToken, CredentialEpoch, User, utcnow

_USERNAME = re.compile(r"^[A-Za-z0-9_.-]{2,64}$")
TOKEN_PREFIX = "fl_"
_LAST_USED_RESOLUTION = dt.timedelta(minutes=1)


def _role(role: Role | str) -> Role:
    try:
        return Role(role)
    except ValueError:
        raise InvalidInput(f"unknown role {role!r}; choose one of {', '.join(r.value for r in Role)}") from None


def create_user(db: Database, username: str, password: str, role: Role | str, *, actor: str = "cli") -> User:
    if not _USERNAME.match(username):
        raise InvalidInput("a username is 2-64 letters, digits, '.', '_' or '-'")
    user = User(username=username, role=_role(role), active=True)
    try:
        user.set_password(password)
    except ValueError as error:
        raise InvalidInput(str(error)) from None
    try:
        with db.transaction() as session:
            session.add(user)
            session.flush()
            audit.record(session, actor, "user.create", "user", user.id, role=user.role.value)
    except IntegrityError:
        raise Conflict(f"user {username!r} already exists") from None
    return user


def add_placeholder_user(session: Session, username: str, *, actor: str) -> User:
    """An inactive annotator with an unusable random password, for answers that name a user
    this store does not have (an import): the row keeps who answered and grants nobody a login.
    Added to ``session``, the caller's transaction."""
    if not _USERNAME.match(username):
        raise InvalidInput(f"{username!r} is not a username: 2-64 letters, digits, '.', '_' or '-'")
    user = User(username=username, role=Role.annotator, active=False)
    user.set_password(secrets.token_urlsafe(32))
    session.add(user)
    session.flush()
    audit.record(session, actor, "user.create", "user", user.id, role=user.role.value, active=False)
    return user


def get_user(db: Database, username: str) -> User:
    with db.session() as session:
        user = session.scalar(select(User).where(User.username == username))
    if user is None:
        raise NotFound(f"no user {username!r}")
    return user


def list_users(db: Database) -> list[User]:
    with db.session() as session:
        return list(session.scalars(select(User).order_by(User.username)))


def authenticate(db: Database, username: str, password: str) -> User | None:
    """The active user with these credentials, or None (the caller says nothing more, so a
    wrong name and a wrong password look the same)."""
    with db.session() as session:
        user = session.scalar(select(User).where(User.username == username))
    if user is None:
        # the same hash work as for a real user, so the response time tells no user names
        check_password_hash(_unknown_user_hash(load_settings().password_hash_method), password)
        return None
    if not user.check_password(password) or not user.active:
        return None
    return user


@functools.cache
def _unknown_user_hash(method: str) -> str:
    return generate_password_hash(secrets.token_urlsafe(16), method=method)


def set_password(db: Database, username: str, password: str, *, actor: str = "cli") -> None:
    """A new password; every session logged in with the old one ends (a copied cookie too)."""
    with db.transaction() as session:
        user = session.scalar(select(User).where(User.username == username))
        if user is None:
            raise NotFound(f"no user {username!r}")
        try:
            user.set_password(password)
        except ValueError as error:
            raise InvalidInput(str(error)) from None
        _end_sessions(user)
        audit.record(session, actor, "user.set_password", "user", user.id)


def set_active(db: Database, username: str, active: bool, *, actor: str = "cli") -> None:
    """Disable or enable an account. Either ends its sessions, so a cookie from before a
    disable stays dead after the enable. Disabling also revokes its API tokens (an enable
    gives back none of the credentials that worked before: new tokens are made for it) and
    gives its leases back to the queue."""
    from store.leasing import release_all_leases  # leasing imports this module

    with db.transaction() as session:
        user = session.scalar(select(User).where(User.username == username))
        if user is None:
            raise NotFound(f"no user {username!r}")
        user.active = active
        _end_sessions(user)
        _raise_epoch(session)
        revoked: list[int] = []
        if not active:
            revoked = list(session.scalars(
                update(ApiToken).where(ApiToken.user_id == user.id, ApiToken.revoked_at.is_(None))
                .values(revoked_at=utcnow()).returning(ApiToken.id)))
            release_all_leases(session, user.id)
        audit.record(session, actor, "user.enable" if active else "user.disable", "user", user.id,
                     **({"revoked_tokens": sorted(revoked)} if revoked else {}))


# the ping a web process checks its connections with (store.db): it reads the credential epoch
EPOCH_PING = "SELECT value FROM credential_epoch WHERE id = 1"


def _raise_epoch(session: Session) -> None:
    """Every token a web process checked before this transaction must be checked again
    (``CredentialEpoch``); in the caller's transaction, so the change and the raise commit together."""
    session.execute(update(CredentialEpoch).where(CredentialEpoch.id == 1).values(value=CredentialEpoch.value + 1))


def credential_epoch(db: Database) -> int | None:
    """The credential epoch now: from the ping of the connection this thread's request scope
    took (no query of its own, ``Database.ping_value``), else read; None on a store migrated
    before it had one."""
    value = db.ping_value()
    if value is not None:
        return int(value)
    with db.session() as session:
        return session.scalar(select(CredentialEpoch.value).where(CredentialEpoch.id == 1))


def _end_sessions(user: User) -> None:
    """Every session cookie issued to ``user`` before now stops working (``app.security``
    compares the version a cookie carries with the row's); in the caller's transaction."""
    user.session_version = User.session_version + 1


def hash_token(token: str) -> str:
    """What the store keeps of a secret token (API tokens, lease tokens): its sha256."""
    return sha256_hex(token.encode())


def create_token(db: Database, username: str, name: str, *, actor: str = "cli") -> tuple[ApiToken, str]:
    """A new token for ``username``; returns the row and the plaintext, which is never stored."""
    if not name.strip():
        raise InvalidInput("a token needs a name (what it is for)")
    plaintext = TOKEN_PREFIX + secrets.token_urlsafe(32)
    with db.transaction() as session:
        user = session.scalar(select(User).where(User.username == username))
        if user is None:
            raise NotFound(f"no user {username!r}")
        token = ApiToken(user_id=user.id, name=name, prefix=plaintext[:10], token_hash=hash_token(plaintext))
        session.add(token)
        session.flush()
        audit.record(session, actor, "token.create", "api_token", token.id, user=username, name=name)
        token.user = user
    return token, plaintext


def list_tokens(db: Database) -> list[ApiToken]:
    with db.session() as session:
        return list(session.scalars(select(ApiToken).order_by(ApiToken.id)))


def revoke_token(db: Database, token_id: int, *, actor: str = "cli") -> None:
    with db.transaction() as session:
        token = session.get(ApiToken, token_id)
        if token is None:
            raise NotFound(f"no token {token_id}")
        if token.revoked_at is not None:
            raise Conflict(f"token {token_id} is already revoked")
        token.revoked_at = utcnow()
        _raise_epoch(session)
        audit.record(session, actor, "token.revoke", "api_token", token_id)


def user_for_token(db: Database, plaintext: str) -> User | None:
    """The active user a bearer token belongs to, or None for an unknown or revoked token.
    ``last_used_at`` is refreshed at most once a minute, so API reads stay reads."""
    token = _live_token(db, hash_token(plaintext))
    if token is None:
        return None
    _touch(db, token.id, token.last_used_at)
    return token.user


def _live_token(db: Database, digest: str) -> ApiToken | None:
    with db.session() as session:
        token = session.scalar(select(ApiToken).where(ApiToken.token_hash == digest))
    return None if token is None or token.revoked_at is not None or not token.user.active else token


def _touch(db: Database, token_id: int, last_used_at: dt.datetime | None) -> dt.datetime | None:
    """Note the token's use when its ``last_used_at`` is older than a minute; what it is now."""
    now = utcnow()
    if last_used_at is not None and now - last_used_at <= _LAST_USED_RESOLUTION:
        return last_used_at
    with db.transaction() as session:
        session.execute(update(ApiToken).where(ApiToken.id == token_id).values(last_used_at=now))
    return now


@dataclass
class _Checked:
    token_id: int
    user: User  # detached, read only
    last_used_at: dt.datetime | None


class TokenCache:
    """``user_for_token`` for a process that serves many requests: the tokens it found good,
    kept while the credential epoch stays what it was when they were checked. Every revoke,
    disable and enable raises the epoch in its own transaction, and the epoch comes with each
    request's connection (``credential_epoch``), so a revoked token fails at the next request
    in every process, without a token query per request. Thread-safe."""

    MAX_TOKENS = 10_000  # beyond this many, start again (they are all looked up again once)

    def __init__(self) -> None:
        self._epoch: int | None = None
        self._checked: dict[str, _Checked] = {}
        self._lock = threading.Lock()

    def user(self, db: Database, plaintext: str) -> User | None:
        epoch = credential_epoch(db)
        if epoch is None:  # a store without the epoch: nothing can be kept
            return user_for_token(db, plaintext)
        digest = hash_token(plaintext)
        with self._lock:
            older = self._epoch is not None and epoch < self._epoch  # a request begun before the last change
            if not older and (epoch != self._epoch or len(self._checked) >= self.MAX_TOKENS):
                self._epoch, self._checked = epoch, {}
            checked = None if older else self._checked.get(digest)
        if older:
            return user_for_token(db, plaintext)
        if checked is None:
            token = _live_token(db, digest)
            if token is None:
                return None  # unknown or refused tokens are not kept: the next try looks again
            checked = _Checked(token.id, token.user, token.last_used_at)
            with self._lock:
                if self._epoch == epoch:
                    self._checked[digest] = checked
        checked.last_used_at = _touch(db, checked.token_id, checked.last_used_at)
        return checked.user
