"""Regression tests of issue 18's defects, each written to fail before its fix: the CSRF
bypass, 5xx on bad input, a refused request that wrote, sessions that outlived a logout,
unlimited password guessing and the missing security headers."""

from __future__ import annotations

import datetime as dt
import re
import time

import pytest
from factories import PASSWORD, make_samples
from flask import Flask
from flask.testing import FlaskClient
from sqlalchemy import func, select

from app import create_app
from store.accounts import create_token
from store.db import Database
from store.enums import LeaseStatus, RoundStatus
from store.models import CollectionRound, Lease, LoginThrottle, Sample, utcnow

INT32_MAX = 2**31 - 1


@pytest.fixture
def csrf_app(db: Database, tmp_path) -> Flask:
    """The app as it is served: CSRF checks on."""
    return create_app({"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(tmp_path / "blobs"),
                       "SECRET_KEY": "test-secret"})


def csrf_token(client: FlaskClient, path: str = "/auth/login") -> str:
    page = client.get(path).get_data(as_text=True)
    match = re.search(r'name="csrf-token" content="([^"]+)"', page)
    assert match, f"no CSRF token on {path}"
    return match.group(1)


def login(client: FlaskClient, username: str, password: str = PASSWORD):
    token = csrf_token(client)
    return client.post("/auth/login", data={"username": username, "password": password, "csrf_token": token})


def _round_status(db: Database, round_id: int) -> RoundStatus:
    with db.session() as session:
        return session.get(CollectionRound, round_id).status


# --- (1) CSRF ---------------------------------------------------------------------------------


def test_junk_bearer_header_does_not_skip_csrf_of_a_cookie_session(csrf_app, db, accounts, blobs):
    """Before: any ``Authorization: Bearer junk`` skipped CSRF while the cookie authenticated."""
    make_samples(db, blobs, 1)
    client = csrf_app.test_client()
    assert login(client, "operator").status_code == 302
    response = client.post("/operate/rounds/1/pause", headers={"Authorization": "Bearer junk"})
    assert response.status_code == 400
    assert _round_status(db, 1) is RoundStatus.running


def test_valid_token_is_used_instead_of_the_cookie(csrf_app, db, accounts):
    """A request with a valid token acts as the token's user, whatever cookie it carries."""
    _, token = create_token(db, "annotator0", "script")
    client = csrf_app.test_client()
    login(client, "admin")
    reply = client.get("/api/whoami", headers={"Authorization": f"Bearer {token}"})
    assert reply.get_json()["username"] == "annotator0"


def test_valid_token_needs_no_csrf(csrf_app, db, accounts, blobs):
    make_samples(db, blobs, 1)
    _, token = create_token(db, "operator", "script")
    response = csrf_app.test_client().post(
        "/operate/rounds/1/pause", headers={"Authorization": f"Bearer {token}", "Accept": "application/json"}
    )
    assert response.status_code == 200
    assert _round_status(db, 1) is RoundStatus.paused


# --- (2) bad input gives 4xx, never 5xx, on both databases ----------------------------------


@pytest.fixture
def any_app(any_db: Database, tmp_path) -> Flask:
    """The app on SQLite and on PostgreSQL (where out-of-range integers used to overflow)."""
    return create_app({"TESTING": True, "DATABASE_URL": any_db.url, "BLOB_DIR": str(tmp_path / "blobs"),
                       "SECRET_KEY": "test-secret", "WTF_CSRF_ENABLED": False})


@pytest.fixture
def admin_headers(any_db: Database) -> dict[str, str]:
    from factories import make_accounts

    make_accounts(any_db)
    _, token = create_token(any_db, "admin", "fuzz")
    return {"Authorization": f"Bearer {token}", "Accept": "application/json"}


HUGE = 2**31


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", f"/operate/rounds/{HUGE}"),
        ("POST", f"/operate/rounds/{HUGE}/pause"),
        ("POST", f"/checkpoints/{HUGE}/publish"),
        ("POST", f"/exam/gold/{HUGE}/unmark"),
        ("GET", f"/rounds/{HUGE}/export.mcap"),
        ("GET", f"/operate/rounds/{10**30}"),
    ],
)
def test_ids_beyond_int32_in_paths_are_not_found(any_app, admin_headers, method, path):
    response = any_app.test_client().open(path, method=method, headers=admin_headers)
    assert response.status_code == 404
    assert "error" in response.get_json()


@pytest.mark.parametrize(
    ("path", "body"),
    [
        ("/operate/rounds", {"name": "r", "category": "long_sleeve", "garment_ids": [HUGE], "episodes": 1}),
        ("/operate/rounds", {"name": "r", "category": "long_sleeve", "garment_ids": [1], "episodes": 10**40}),
        ("/exam/gold", {"sample_id": HUGE, "annotation_id": 1}),
        ("/exam/gold", {"sample_id": -HUGE - 1, "annotation_id": 1}),
        ("/operate/rounds", {"name": "r", "category": "long_sleeve", "garment_ids": [str(HUGE)], "episodes": 1}),
        ("/exam/gold", {"sample_id": "99999999999", "annotation_id": 1}),
    ],
)
def test_integers_beyond_int32_in_json_are_refused(any_app, admin_headers, path, body):
    response = any_app.test_client().post(path, json=body, headers=admin_headers)
    assert response.status_code == 422
    assert "2^31" in response.get_json()["error"]


@pytest.mark.parametrize(
    ("path", "form"),
    [
        ("/operate/rounds", {"name": "r", "category": "long_sleeve", "garment_ids": str(HUGE), "episodes": "1"}),
        ("/exam/gold", {"sample_id": "99999999999", "annotation_id": "1"}),
    ],
)
def test_integers_beyond_int32_in_forms_are_refused(any_app, admin_headers, path, form):
    response = any_app.test_client().post(path, data=form, headers=admin_headers)
    assert response.status_code == 422
    assert "2^31" in response.get_json()["error"]


@pytest.mark.parametrize(
    "body",
    [
        {"token": "x", "idempotency_key": "a\x00b", "annotation": {"action": "invalid", "invalid_reason": "r"}},
        {"token": "x", "idempotency_key": "k", "annotation": {"action": "invalid", "invalid_reason": "a\x00"}},
        {"token": "x\x00", "idempotency_key": "k", "annotation": {}},
        {"token": "x", "idempotency_key": "k" * 129, "annotation": {}},
        {"token": "x", "idempotency_key": "k", "annotation": {"seconds_spent": float("nan")}},
    ],
)
def test_nul_bytes_long_keys_and_nan_in_json_are_refused(any_app, any_db, body):
    from factories import make_accounts

    make_accounts(any_db)
    _, token = create_token(any_db, "annotator0", "fuzz")
    response = any_app.test_client().post("/api/submit", json=body, headers={"Authorization": f"Bearer {token}"})
    assert response.status_code == 422
    assert "error" in response.get_json()


def test_nul_byte_in_the_login_form_is_refused(any_app, any_db):
    from factories import make_accounts

    make_accounts(any_db)
    response = any_app.test_client().post("/auth/login", data={"username": "ad\x00min", "password": PASSWORD})
    assert response.status_code == 422


@pytest.mark.parametrize("depth", [64, 50_000])
def test_deeply_nested_json_is_refused(any_app, any_db, depth):
    from factories import make_accounts

    make_accounts(any_db)
    _, token = create_token(any_db, "annotator0", "fuzz")
    body = '{"token": "x", "idempotency_key": "k", "annotation": ' + "[" * depth + "]" * depth + "}"
    response = any_app.test_client().post("/api/submit", data=body, content_type="application/json",
                                          headers={"Authorization": f"Bearer {token}"})
    assert response.status_code == 400
    assert "nested" in response.get_json()["error"]


def test_a_body_over_the_size_limit_is_refused(any_app, any_db):
    from factories import make_accounts

    make_accounts(any_db)
    _, token = create_token(any_db, "annotator0", "fuzz")
    body = '{"token": "' + "x" * (3 * 1024 * 1024) + '"}'
    response = any_app.test_client().post("/api/heartbeat", data=body, content_type="application/json",
                                          headers={"Authorization": f"Bearer {token}"})
    assert response.status_code == 413
    assert "error" in response.get_json()


# --- (3) a refused request writes nothing ---------------------------------------------------


def _live_leases(db: Database) -> int:
    with db.session() as session:
        return session.scalar(select(func.count(Lease.id)).where(Lease.status == LeaseStatus.live))


def test_lease_for_an_unknown_view_is_refused_before_leasing(app, db, accounts, blobs):
    """Before: 404, but a live lease had been committed and held the sample for the lease time."""
    make_samples(db, blobs, 1)
    _, token = create_token(db, "annotator0", "script")
    response = app.test_client().post("/api/lease", json={"view": "no-such-view"},
                                      headers={"Authorization": f"Bearer {token}"})
    assert response.status_code == 404
    assert _live_leases(db) == 0


# --- (4) sessions and accounts --------------------------------------------------------------


def test_a_session_cookie_copied_before_logout_is_dead_after_it(app, accounts):
    client = app.test_client()
    client.post("/auth/login", data={"username": "annotator0", "password": PASSWORD})
    stolen = client.get_cookie("session").value
    assert client.get("/api/whoami").status_code == 200
    client.post("/auth/logout")
    thief = app.test_client()
    thief.set_cookie("session", stolen)
    assert thief.get("/api/whoami").status_code == 401


@pytest.fixture
def any_accounts_app(any_app, any_db):
    from factories import make_accounts

    make_accounts(any_db)
    return any_app


def _logged_in(app: Flask, username: str = "annotator0"):
    client = app.test_client()
    assert client.post("/auth/login", data={"username": username, "password": PASSWORD}).status_code == 302
    assert client.get("/api/whoami").status_code == 200
    return client


def _cookie_dead(app: Flask, cookie: str) -> bool:
    copy = app.test_client()
    copy.set_cookie("session", cookie)
    return copy.get("/api/whoami", headers={"Accept": "application/json"}).status_code == 401


def test_a_session_made_before_users_set_password_is_refused_after_it(any_accounts_app, any_db, monkeypatch):
    """Issue 29 item 4. Before: ``foldloop users set-password`` left every session logged in
    with the old password working, a copied cookie included."""
    from click.testing import CliRunner

    from foldloop.cli import main

    client = _logged_in(any_accounts_app)
    copied = client.get_cookie("session").value
    monkeypatch.setenv("FOLDLOOP_DATABASE_URL", any_db.url)
    result = CliRunner().invoke(main, ["users", "set-password", "annotator0", "--password", "a-new-password-9"])
    assert result.exit_code == 0, result.output
    assert client.get("/api/whoami", headers={"Accept": "application/json"}).status_code == 401
    assert _cookie_dead(any_accounts_app, copied)
    # the new password logs in, and that session works
    fresh = any_accounts_app.test_client()
    assert fresh.post("/auth/login", data={"username": "annotator0", "password": "a-new-password-9"}).status_code == 302
    assert fresh.get("/api/whoami").status_code == 200


def test_disable_then_enable_does_not_revive_old_sessions(any_accounts_app, any_db):
    """Before: disabling refused the cookie only while the account was disabled; enabling it
    again made every old cookie work again."""
    from store.accounts import set_active

    client = _logged_in(any_accounts_app)
    copied = client.get_cookie("session").value
    set_active(any_db, "annotator0", False)
    set_active(any_db, "annotator0", True)
    assert client.get("/api/whoami", headers={"Accept": "application/json"}).status_code == 401
    assert _cookie_dead(any_accounts_app, copied)
    assert _logged_in(any_accounts_app).get("/api/whoami").get_json()["username"] == "annotator0"


def test_enabling_again_ends_sessions_too(any_accounts_app, any_db):
    """A session is refused while its account is disabled, and one from before the enable (the
    account was enabled twice, say) is refused after it: every change of the active flag ends them."""
    from store.accounts import set_active

    client = _logged_in(any_accounts_app)
    set_active(any_db, "annotator0", True)  # already active: still a new epoch
    assert client.get("/api/whoami", headers={"Accept": "application/json"}).status_code == 401


def test_disabling_revokes_the_accounts_tokens_and_gives_its_leases_back(any_accounts_app, any_db, tmp_path):
    """Disable is how an admin cuts an account off: its API tokens are revoked (enabling it
    again brings none back; a new token is made), and its leases go back to the queue at once
    instead of when they expire."""
    from store.accounts import list_tokens, set_active

    blobs = any_accounts_app.extensions["foldloop.store"][1]
    make_samples(any_db, blobs, 1)
    _, token = create_token(any_db, "annotator0", "script")
    headers = {"Authorization": f"Bearer {token}", "Accept": "application/json"}
    client = any_accounts_app.test_client()
    assert client.post("/api/lease", json={}, headers=headers).get_json()["lease"] is not None
    assert _live_leases(any_db) == 1
    set_active(any_db, "annotator0", False)
    assert _live_leases(any_db) == 0
    assert client.get("/api/whoami", headers=headers).status_code == 401
    set_active(any_db, "annotator0", True)
    assert client.get("/api/whoami", headers=headers).status_code == 401
    assert all(row.revoked_at is not None for row in list_tokens(any_db))
    _, fresh = create_token(any_db, "annotator0", "after enabling")
    assert client.get("/api/whoami", headers={"Authorization": f"Bearer {fresh}"}).status_code == 200


def _token_queries(engine, run) -> int:
    """How many statements ``run()`` sends that read the API tokens."""
    from sqlalchemy import event

    seen: list[str] = []

    def statement(_conn, _cursor, sql, *_args) -> None:
        if "FROM api_tokens" in sql:
            seen.append(sql)

    event.listen(engine, "before_cursor_execute", statement)
    try:
        run()
    finally:
        event.remove(engine, "before_cursor_execute", statement)
    return len(seen)


def test_a_token_is_looked_up_once_and_its_revocation_is_seen_at_the_next_request(any_accounts_app, any_db):
    """The web process keeps the tokens it checked while the credential epoch holds (it comes
    with each request's connection, as its ping): ten requests cost one token query, and a
    revoke, or a disable, in another process fails the very next request."""
    from store.accounts import list_tokens, revoke_token, set_active

    engine = any_accounts_app.extensions["foldloop.store"][0].engine
    _, token = create_token(any_db, "annotator0", "script")
    _, other = create_token(any_db, "annotator1", "script")
    client = any_accounts_app.test_client()
    whoami = lambda plaintext: client.get("/api/whoami", headers={"Authorization": f"Bearer {plaintext}"})  # noqa: E731
    assert _token_queries(engine, lambda: [whoami(token) for _ in range(10)]) == 1
    assert all(whoami(token).status_code == 200 for _ in range(3))
    revoke_token(any_db, list_tokens(any_db)[0].id)  # another process: the app's cache is not told
    assert whoami(token).status_code == 401
    assert whoami(other).status_code == 200  # looked up again after the change, and still good
    set_active(any_db, "annotator1", False)
    assert whoami(other).status_code == 401


def test_the_connections_ping_brings_the_credential_epoch(any_db):
    """The ping a web process checks its connections out with reads the epoch (no query of
    its own per request); a revoke raises it."""
    from factories import make_accounts

    from store.accounts import EPOCH_PING, credential_epoch, revoke_token

    make_accounts(any_db)
    pinged = Database(any_db.url, ping=EPOCH_PING)
    try:
        with pinged.scope():
            before = pinged.ping_value()
            assert before == credential_epoch(pinged) and before is not None
        row, _ = create_token(pinged, "annotator0", "script")
        revoke_token(pinged, row.id)
        with pinged.scope():
            assert pinged.ping_value() == before + 1
        assert pinged.ping_value() is None  # outside a request's scope there is no ping to read
        assert credential_epoch(pinged) == before + 1
    finally:
        pinged.dispose()


# --- the login rate limit: per (account, address), growing waits ------------------------------


def _throttle(db: Database, username: str, address: str = "127.0.0.1") -> LoginThrottle | None:
    with db.session() as session:
        return session.get(LoginThrottle, (username, address))


def _wrong(client: FlaskClient, username: str = "annotator0", address: str = "127.0.0.1"):
    return client.post("/auth/login", data={"username": username, "password": "wrong-password"},
                       environ_base={"REMOTE_ADDR": address}, headers={"Accept": "application/json"})


def _right(client: FlaskClient, username: str = "annotator0", address: str = "127.0.0.1"):
    return client.post("/auth/login", data={"username": username, "password": PASSWORD},
                       environ_base={"REMOTE_ADDR": address}, headers={"Accept": "application/json"})


def test_wrong_passwords_make_one_address_wait_across_processes(app, db, accounts, tmp_path):
    """Before this limit: 40 wrong passwords in a row, then the right one logged in. The count
    lives in the database, so a second web process (a second app on the same database) sees it."""
    from app.security import FREE_FAILURES

    client = app.test_client()
    for _ in range(FREE_FAILURES):
        assert _wrong(client).status_code == 200
    other_process = create_app({"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(tmp_path / "blobs"),
                                "SECRET_KEY": "test-secret", "WTF_CSRF_ENABLED": False})
    response = _right(other_process.test_client())
    assert response.status_code == 429
    assert int(response.headers["Retry-After"]) >= 1
    assert "error" in response.get_json()
    assert _throttle(db, "annotator0").failures == FREE_FAILURES  # a refused try is not checked, nor counted


def test_guesses_from_elsewhere_do_not_lock_the_owner_out(app, db, accounts):
    """Issue 29 item 3. Before: 10 wrong passwords from any addresses locked the account for
    15 minutes from every address, its owner's included."""
    client = app.test_client()
    for attempt in range(12):
        _wrong(client, address=f"10.0.0.{attempt}")
    # one attacker's address, far along its waits
    from app.security import take_login_try

    start = utcnow()
    for minute in range(60):
        take_login_try(db, "annotator0", "198.51.100.7", now=start + dt.timedelta(minutes=minute))
    assert _throttle(db, "annotator0", "198.51.100.7").failures > 10
    assert _right(client, address="10.9.9.9").status_code == 302


def test_one_persons_typos_do_not_lock_out_everyone_behind_their_address(app, db, accounts):
    """Issue 29 item 3. Before: 30 wrong passwords from one address (a lab's NAT) refused every
    login from it for 15 minutes, whoever it was. Now they count against the names typed only."""
    client = app.test_client()
    for attempt in range(40):
        _wrong(client, username=["annotatr0", "anotator0", "annotator0 ", "guess"][attempt % 4])
    assert _right(client, username="annotator1").status_code == 302
    assert _right(client, username="annotator0").status_code == 302


def test_waits_grow_from_the_free_tries_and_stop_at_the_longest(any_db):
    from app.security import FIRST_WAIT, FORGET_AFTER, FREE_FAILURES, LONGEST_WAIT, take_login_try, wait_after

    assert [wait_after(n) for n in range(FREE_FAILURES)] == [dt.timedelta(0)] * FREE_FAILURES
    assert wait_after(FREE_FAILURES) == FIRST_WAIT
    assert wait_after(FREE_FAILURES + 3) == 8 * FIRST_WAIT
    assert wait_after(FREE_FAILURES + 40) == LONGEST_WAIT
    now = utcnow()
    for _ in range(FREE_FAILURES):
        assert take_login_try(any_db, "annotator0", "10.0.0.1", now=now) == 0
    waits = []
    for _ in range(16):  # each try as soon as it is let through
        wait = take_login_try(any_db, "annotator0", "10.0.0.1", now=now)
        assert wait > 0
        assert take_login_try(any_db, "annotator0", "10.0.0.1", now=now + dt.timedelta(seconds=wait - 1)) > 0
        waits.append(wait)
        now += dt.timedelta(seconds=wait)
        assert take_login_try(any_db, "annotator0", "10.0.0.1", now=now) == 0
    assert waits[:4] == [1, 2, 4, 8]
    assert max(waits) == LONGEST_WAIT.total_seconds() == waits[-1]
    # another address, and another account from this address, start with their free tries
    assert take_login_try(any_db, "annotator0", "10.0.0.2", now=now) == 0
    assert take_login_try(any_db, "annotator1", "10.0.0.1", now=now) == 0
    # quiet for FORGET_AFTER: forgotten
    later = now + FORGET_AFTER + dt.timedelta(seconds=1)
    assert take_login_try(any_db, "annotator0", "10.0.0.1", now=later) == 0
    assert _throttle(any_db, "annotator0", "10.0.0.1").failures == 1
    # and the other forgotten pairs are gone from the table, not only ignored
    assert _throttle(any_db, "annotator0", "10.0.0.2") is None and _throttle(any_db, "annotator1", "10.0.0.1") is None


def test_a_right_password_clears_only_its_own_address(app, db, accounts):
    client = app.test_client()
    for address in ("127.0.0.1", "10.0.0.5"):
        for _ in range(3):
            _wrong(client, address=address)
    assert _right(client).status_code == 302
    assert _throttle(db, "annotator0") is None
    assert _throttle(db, "annotator0", "10.0.0.5").failures == 3  # someone else guessing keeps their count


def test_unknown_and_real_users_cost_the_same_work(app, db, monkeypatch):
    """Before: 100+ ms for a real user (the password hash was checked), under 10 ms for an
    unknown one. With a hash that costs ~50 ms, both now take it."""
    from store.accounts import create_user
    from store.enums import Role

    monkeypatch.setenv("FOLDLOOP_PASSWORD_HASH_METHOD", "pbkdf2:sha256:150000")
    create_user(db, "slowhash", PASSWORD, Role.annotator)
    client = app.test_client()

    def seconds(username: str) -> float:
        start = time.perf_counter()
        client.post("/auth/login", data={"username": username, "password": "wrong-password"},
                    environ_base={"REMOTE_ADDR": f"10.1.{len(username)}.1"})
        return time.perf_counter() - start

    # the least of a few tries each: load on the machine only ever adds time
    known = min(seconds("slowhash") for _ in range(4))
    unknown = min(seconds("nosuchuser") for _ in range(4))
    assert known > 0.02
    assert unknown > 0.5 * known, (known, unknown)


def test_pages_carry_security_headers(app):
    response = app.test_client().get("/auth/login")
    assert response.headers["X-Frame-Options"] == "DENY"
    assert response.headers["X-Content-Type-Options"] == "nosniff"
    policy = response.headers["Content-Security-Policy"]
    assert "frame-ancestors 'none'" in policy and "default-src 'self'" in policy and "script-src 'self'" in policy


def test_the_policy_lets_the_annotation_page_frame_its_3d_view(app):
    from app.security import content_security_policy

    assert "frame-src http://127.0.0.1:8080 https://127.0.0.1:8080" in content_security_policy("127.0.0.1", 8080)
    assert "frame-src 'none'" in content_security_policy("127.0.0.1", None)


def test_secure_cookies_setting_and_proxy_fix(db, tmp_path, accounts, monkeypatch):
    monkeypatch.setenv("FOLDLOOP_SECURE_COOKIES", "1")
    monkeypatch.setenv("FOLDLOOP_PROXY_HOPS", "1")
    served = create_app({"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(tmp_path / "blobs"),
                         "SECRET_KEY": "test-secret", "WTF_CSRF_ENABLED": False})
    client = served.test_client()
    response = client.post("/auth/login", data={"username": "annotator0", "password": PASSWORD},
                           headers={"X-Forwarded-Proto": "https", "X-Forwarded-For": "203.0.113.7"})
    assert response.status_code == 302
    assert "Secure" in response.headers["Set-Cookie"] and "HttpOnly" in response.headers["Set-Cookie"]
    client.post("/auth/login", data={"username": "annotator0", "password": "wrong-password"},
                headers={"X-Forwarded-For": "203.0.113.7"})
    with db.session() as session:
        assert session.scalar(select(LoginThrottle.address)) == "203.0.113.7"  # the client's, not the proxy's
    assert "Strict-Transport-Security" in response.headers


def test_cookies_are_not_secure_by_default(app, accounts):
    response = app.test_client().post("/auth/login", data={"username": "annotator0", "password": PASSWORD})
    assert "Secure" not in response.headers["Set-Cookie"]


def test_foldloop_web_warns_when_exposed_with_bootstrap_passwords(db, accounts, tmp_path, capsys):
    from app.cli import warn_if_exposed
    from store.accounts import set_password

    kept = tmp_path / "accounts.txt"
    kept.write_text(f"admin {PASSWORD}\noperator {PASSWORD}\nannotator0 not-the-password\n")
    assert warn_if_exposed("127.0.0.1", db, kept) == []
    assert warn_if_exposed("::1", db, kept) == []
    assert warn_if_exposed("0.0.0.0", db, kept) == ["admin", "operator"]
    assert "WARNING: serving on 0.0.0.0" in capsys.readouterr().err
    set_password(db, "admin", "a-new-password")
    set_password(db, "operator", "a-new-password")
    assert warn_if_exposed("192.0.2.10", db, kept) == []
    assert capsys.readouterr().err == ""


# --- (5) the 3D view's bind token is tied to the login session ------------------------------


@pytest.fixture
def served_viewer(app):
    from app.viewer import start_viewer

    viewer = start_viewer(app, "127.0.0.1", 0)
    yield viewer
    viewer.server.stop()


def _handshake(viewer, caplog, token: str, cookie: str) -> bool:
    """Open the viser websocket as the iframe does; whether the viewer bound it to a view
    (it logs either "bound to view" or "refused" once its connect callback ran)."""
    import msgspec
    import viser
    from viser._messages import ViewerCameraMessage
    from websockets.sync.client import connect

    caplog.clear()
    # viser counts a client as connected at its first camera message, as the browser sends it
    camera = ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 1.0), fov=1.3, near=0.01, far=100.0,
                                 image_height=480, image_width=640, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))
    with connect(f"ws://127.0.0.1:{viewer.port}/?bind={token}", additional_headers={"Cookie": cookie},
                 subprotocols=[f"viser-v{viser.__version__}"]) as websocket:
        websocket.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            messages = [record.getMessage() for record in caplog.records]
            if any("bound to view" in message for message in messages):
                return True
            if any("refused" in message for message in messages):
                return False
            time.sleep(0.02)
    raise AssertionError("the viewer never answered the handshake")


def test_the_3d_view_binds_only_its_users_current_session(app, accounts, served_viewer, caplog):
    """Before: the iframe URL worked for anyone who had it, from any session, and went on
    streaming after its user logged out."""
    owner, stranger = app.test_client(), app.test_client()
    owner.post("/auth/login", data={"username": "annotator0", "password": PASSWORD})
    stranger.post("/auth/login", data={"username": "annotator1", "password": PASSWORD})
    caplog.set_level("INFO", logger="app.viewer")
    owner_cookie = f"session={owner.get_cookie('session').value}"
    stranger_cookie = f"session={stranger.get_cookie('session').value}"

    _, token = served_viewer.open_view(accounts.annotators[0].id)
    assert not _handshake(served_viewer, caplog, token, stranger_cookie)
    assert not _handshake(served_viewer, caplog, token, "")
    assert _handshake(served_viewer, caplog, token, owner_cookie)

    owner.post("/auth/logout")
    assert served_viewer.close_views(accounts.annotators[0].id) == 0  # logout closed them already
    _, fresh = served_viewer.open_view(accounts.annotators[0].id)
    assert not _handshake(served_viewer, caplog, fresh, owner_cookie)  # the copied cookie died at logout


# --- (5) leases: a cap per annotator, idempotent lease requests, release at logout ----------


def _lease(client: FlaskClient, headers: dict[str, str], **body) -> dict:
    response = client.post("/api/lease", json=body, headers=headers)
    assert response.status_code == 200, response.get_json()
    return response.get_json()["lease"]


def _user_live_leases(db: Database, user_id: int) -> int:
    with db.session() as session:
        return session.scalar(select(func.count(Lease.id)).where(Lease.status == LeaseStatus.live,
                                                                 Lease.user_id == user_id))


def test_one_annotator_holds_one_live_lease_by_default(any_app, any_db, tmp_path):
    """Before: one token held 25 live leases from 25 calls, locking the queue."""
    from factories import make_accounts
    from store.blobs import LocalBlobStore

    accounts = make_accounts(any_db)
    make_samples(any_db, LocalBlobStore(tmp_path / "blobs"), 6, points=300)
    _, token = create_token(any_db, "annotator0", "script")
    headers = {"Authorization": f"Bearer {token}"}
    client = any_app.test_client()
    grants = [_lease(client, headers) for _ in range(6)]
    assert _user_live_leases(any_db, accounts.annotators[0].id) == 1
    assert client.post("/api/heartbeat", json={"token": grants[-1]["token"]}, headers=headers).status_code == 200
    assert client.post("/api/heartbeat", json={"token": grants[0]["token"]}, headers=headers).status_code == 409


def test_the_live_lease_cap_is_a_setting(db, accounts, blobs, tmp_path, monkeypatch):
    monkeypatch.setenv("FOLDLOOP_MAX_LIVE_LEASES", "3")
    served = create_app({"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(tmp_path / "blobs"),
                         "SECRET_KEY": "test-secret", "WTF_CSRF_ENABLED": False})
    make_samples(db, blobs, 5, points=300)
    _, token = create_token(db, "annotator0", "script")
    for _ in range(5):
        _lease(served.test_client(), {"Authorization": f"Bearer {token}"})
    assert _user_live_leases(db, accounts.annotators[0].id) == 3


def test_a_retried_lease_request_gets_the_same_lease(app, db, accounts, blobs):
    """Before: /api/lease had no idempotency key, so a lease whose reply was lost stayed live."""
    make_samples(db, blobs, 3, points=300)
    _, token = create_token(db, "annotator0", "script")
    headers = {"Authorization": f"Bearer {token}"}
    client = app.test_client()
    lost = _lease(client, headers, idempotency_key="page-1")
    again = _lease(client, headers, idempotency_key="page-1")
    assert (again["lease_id"], again["sample_id"]) == (lost["lease_id"], lost["sample_id"])
    assert _user_live_leases(db, accounts.annotators[0].id) == 1
    # the reply that came through is the one that works
    assert client.post("/api/heartbeat", json={"token": again["token"]}, headers=headers).status_code == 200
    assert client.post("/api/skip", json={"token": again["token"]}, headers=headers).status_code == 200
    reused = client.post("/api/lease", json={"idempotency_key": "page-1"}, headers=headers)
    assert reused.status_code == 409 and "released" in reused.get_json()["error"]


def test_logout_gives_the_users_leases_back(app, db, accounts, blobs):
    """Before: logging out left the lease live for the whole lease time."""
    make_samples(db, blobs, 2, points=300)
    client = app.test_client()
    client.post("/auth/login", data={"username": "annotator0", "password": PASSWORD})
    _lease(client, {})
    assert _user_live_leases(db, accounts.annotators[0].id) == 1
    client.post("/auth/logout")
    assert _user_live_leases(db, accounts.annotators[0].id) == 0
    with db.session() as session:
        assert session.scalar(select(func.sum(Sample.leases_live))) == 0


def test_a_json_body_that_is_not_an_object_is_refused(any_app, any_db):
    """Found by the fuzz: a bare ``true`` posted to the login form raised TypeError in Flask-WTF."""
    response = any_app.test_client().post("/auth/login", data="true", content_type="application/json",
                                          headers={"Accept": "application/json"})
    assert response.status_code == 422
    assert "JSON object" in response.get_json()["error"]


def test_an_idempotency_key_reused_on_another_lease_is_a_conflict(app, db, accounts, blobs):
    """Before: the second submit answered ``repeated: true`` with the first sample's id, and
    the second lease stayed live unanswered."""
    make_samples(db, blobs, 2, points=300)
    _, token = create_token(db, "annotator0", "script")
    headers = {"Authorization": f"Bearer {token}"}
    client = app.test_client()
    answer = {"action": "invalid", "invalid_reason": "blurred"}
    first = _lease(client, headers)
    assert client.post("/api/submit", json={"token": first["token"], "idempotency_key": "k", "annotation": answer},
                       headers=headers).status_code == 200
    second = _lease(client, headers)
    reused = client.post("/api/submit", json={"token": second["token"], "idempotency_key": "k", "annotation": answer},
                         headers=headers)
    assert reused.status_code == 409 and "another lease" in reused.get_json()["error"]
    # the retry of the first submit is still answered as a repeat
    again = client.post("/api/submit", json={"token": first["token"], "idempotency_key": "k", "annotation": answer},
                        headers=headers)
    assert again.status_code == 200 and again.get_json()["repeated"] is True
    assert client.post("/api/heartbeat", json={"token": second["token"]}, headers=headers).status_code == 200
