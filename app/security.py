"""What the web app does for its users' safety beyond checking who they are (``app.auth``):

- **Headers** on every response: a Content-Security-Policy that allows only this site's own
  scripts, styles (inline ones too: the templates use them), images and fetch calls, and as
  the only frame the 3D view, which viser serves on another port of the same host; no site
  may frame ours (``frame-ancestors 'none'``, and ``X-Frame-Options`` for older browsers).
  Four headers do not need flask-talisman, and talisman's fixed policy could not name the
  viser port of the host the browser used.
- **Sessions end at logout everywhere**: a session cookie carries the user's
  ``session_version`` from the moment it was issued; logout raises the version on the user row,
  so every copy of the cookie (another tab, a stolen one) stops working. So do a new password
  and disabling or enabling the account (``store.accounts``: the CLI runs them), so a cookie
  from before a disable is not revived by the enable.
- **Login rate limit** per (account, address), counted in the database (``LoginThrottle``),
  so several web processes share one count: ``FREE_FAILURES`` wrong passwords in a row from one
  address for one account cost nothing, each one after that makes the pair wait, ``FIRST_WAIT``
  doubling up to ``LONGEST_WAIT``, before its next password is checked (429 with Retry-After).
  An attacker at one address slows to one guess per ``LONGEST_WAIT`` while the account's owner,
  from another address, logs in as ever; the other people behind a lab's NAT address are not
  held back by one person's typos, which count only against the names typed. A try takes its
  turn atomically before its password is checked (``take_login_try``: a row lock, or SQLite's
  write lock), so parallel tries cannot check more passwords than the count allows. A right
  password clears the pair's count; ``FORGET_AFTER`` without a wrong one forgets it.
- **Behind a TLS proxy**: ``FOLDLOOP_PROXY_HOPS`` trusted proxies (werkzeug's ProxyFix; 0, off,
  by default) give the client's address and scheme; ``FOLDLOOP_SECURE_COOKIES`` marks the
  cookies Secure, and HTTPS responses say Strict-Transport-Security.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Callable
from typing import Any

from flask import Flask, Response, current_app, request, session
from itsdangerous import BadSignature
from sqlalchemy import delete, select, tuple_, update
from werkzeug.http import parse_cookie
from werkzeug.middleware.proxy_fix import ProxyFix

from app import store_of

from store.db import Database
from store.leasing import release_all_leases
from store.models import LoginThrottle, User, utcnow

FREE_FAILURES = 5  # wrong passwords in a row one (account, address) makes before it waits
FIRST_WAIT = dt.timedelta(seconds=1)  # the wait after the FREE_FAILURES-th, doubled after each further one
LONGEST_WAIT = dt.timedelta(minutes=15)
FORGET_AFTER = dt.timedelta(hours=1)  # a pair with no wrong password for this long starts again
PRUNE_BATCH = 100  # forgotten pairs removed by one try at most
SESSION_VERSION_KEY = "sv"
HSTS_SECONDS = 180 * 24 * 3600


# --- headers ----------------------------------------------------------------------------------


def content_security_policy(host: str, viser_port: int | None) -> str:
    """The policy for a page served to ``host``: the 3D view's iframe may come from viser on
    that host (either scheme, as the page itself), nothing else may be framed."""
    frames = f"http://{host}:{viser_port} https://{host}:{viser_port}" if viser_port else "'none'"
    return "; ".join([
        "default-src 'self'",
        "script-src 'self'",
        "style-src 'self' 'unsafe-inline'",
        "img-src 'self' data:",
        "connect-src 'self'",
        f"frame-src {frames}",
        "frame-ancestors 'none'",
        "object-src 'none'",
        "base-uri 'self'",
        "form-action 'self'",
    ])


def _page_host() -> str:
    """The host name the browser used, as the annotation page builds the iframe URL from it."""
    from app.annotate import _page_host as page_host

    return page_host()


def _security_headers(response: Response) -> Response:
    viewer = current_app.extensions.get("foldloop.viewer")
    response.headers.setdefault(
        "Content-Security-Policy", content_security_policy(_page_host(), viewer.port if viewer else None)
    )
    response.headers.setdefault("X-Frame-Options", "DENY")
    response.headers.setdefault("X-Content-Type-Options", "nosniff")
    response.headers.setdefault("Referrer-Policy", "same-origin")
    if request.is_secure:
        response.headers.setdefault("Strict-Transport-Security", f"max-age={HSTS_SECONDS}")
    return response


# --- sessions -----------------------------------------------------------------------------------


def start_session(user: User) -> None:
    """Mark the new login's session with the user's current session version."""
    session[SESSION_VERSION_KEY] = user.session_version


def _is_current(user: User | None, version: object) -> bool:
    return user is not None and user.active and version == user.session_version


def session_is_current(user: User) -> bool:
    """Whether this request's session cookie was issued since the user's last logout (and
    the account is still active)."""
    return _is_current(user, session.get(SESSION_VERSION_KEY))


def cookie_session_user(app: Flask) -> Callable[[str], int | None]:
    """For the 3D view's websocket handshake, which reaches viser's port with the app's
    cookies (cookies ignore ports): the user whose current login session a Cookie header
    carries, or None. Read with the app's own session serializer, as Flask reads it."""
    serializer = app.session_interface.get_signing_serializer(app)  # type: ignore[attr-defined]
    name, max_age = app.config["SESSION_COOKIE_NAME"], int(app.permanent_session_lifetime.total_seconds())

    def user_of(cookie_header: str) -> int | None:
        value = parse_cookie(cookie_header).get(name)
        try:
            data = serializer.loads(value, max_age=max_age) if value and serializer else {}
        except BadSignature:
            return None
        user_id = str(data.get("_user_id", ""))
        if not user_id.isdigit():
            return None
        with store_of(app)[0].session() as reader:
            user = reader.get(User, int(user_id))
        return user.id if user is not None and _is_current(user, data.get(SESSION_VERSION_KEY)) else None

    return user_of


def end_sessions(db: Database, user_id: int) -> None:
    """Logout: every session cookie this user holds, anywhere, stops working, their leases
    go back to the queue and their 3D views close."""
    with db.transaction() as transaction:  # one: never sessions ended with leases still held, nor the reverse
        transaction.execute(update(User).where(User.id == user_id).values(session_version=User.session_version + 1))
        release_all_leases(transaction, user_id)
    viewer = current_app.extensions.get("foldloop.viewer")
    if viewer is not None:
        viewer.close_views(user_id)


# --- login rate limit ---------------------------------------------------------------------------


def client_address() -> str:
    """The client's address (the proxy's client with ProxyFix), as the failures store it."""
    return (request.remote_addr or "unknown")[:64]


def wait_after(failures: int) -> dt.timedelta:
    """How long a pair waits before its next try once it has made ``failures`` wrong tries in a row."""
    if failures < FREE_FAILURES:
        return dt.timedelta(0)
    return min(FIRST_WAIT * 2 ** min(failures - FREE_FAILURES, 32), LONGEST_WAIT)


def _insert(db: Database) -> Callable[..., Any]:
    if db.dialect == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    else:
        from sqlalchemy.dialects.sqlite import insert
    return insert


def take_login_try(db: Database, username: str, address: str, *, now: dt.datetime | None = None) -> int:
    """Whether this account may have a password checked from this address now: 0 when it may,
    and then the try is counted as a wrong one (``clear_failures`` forgets it when the
    password is right); else the seconds until it may, and nothing is counted. One
    transaction with the pair's row locked, so of parallel tries only as many as the count
    allows get a 0. Pairs not heard from in ``FORGET_AFTER`` are forgotten."""
    now = now or utcnow()
    key = {"username": username[:64], "address": address[:64]}
    with db.transaction() as transaction:
        # forget stale pairs, skipping rows another try holds, so this never waits on one
        stale = (select(LoginThrottle.username, LoginThrottle.address)
                 .where(LoginThrottle.last_failure_at < now - FORGET_AFTER)
                 .limit(PRUNE_BATCH).with_for_update(skip_locked=True))
        transaction.execute(delete(LoginThrottle).where(
            tuple_(LoginThrottle.username, LoginThrottle.address).in_(stale)))
        transaction.execute(_insert(db)(LoginThrottle)
                            .values(**key, failures=0, last_failure_at=now, next_try_at=now)
                            .on_conflict_do_nothing())
        row = transaction.scalars(select(LoginThrottle).filter_by(**key).with_for_update()).one()
        if row.next_try_at > now:
            return math.ceil((row.next_try_at - now).total_seconds())
        row.failures = (0 if now - row.last_failure_at > FORGET_AFTER else row.failures) + 1
        row.last_failure_at = now
        row.next_try_at = now + wait_after(row.failures)
    return 0


def clear_failures(db: Database, username: str, address: str) -> None:
    """A right password: this pair's count starts again (the account's pairs with other
    addresses, someone else guessing, keep theirs)."""
    with db.transaction() as transaction:
        transaction.execute(delete(LoginThrottle).where(LoginThrottle.username == username[:64],
                                                        LoginThrottle.address == address[:64]))


def init_app(app: Flask) -> None:
    app.after_request(_security_headers)
    hops = int(app.config.get("PROXY_HOPS", 0))
    if hops:
        app.wsgi_app = ProxyFix(app.wsgi_app, x_for=hops, x_proto=hops, x_host=hops)  # type: ignore[method-assign]
