"""Who may call what: every route of the app (read from ``url_map``, so a new route is in the
matrix by itself and fails here until it is written into ``ACCESS``) x every method x every
kind of caller, against the answer written down in ``ACCESS``.

Callers: anonymous; annotator, operator and admin, each by session cookie (with its CSRF
token) and by API token; a revoked token; a disabled user's cookie and token. Expected:
callers the app must not know get 401 (JSON, since they ask for it), a known user of the
wrong role 403, an allowed one anything but 401/403 (a 404 for an id that does not exist is
fine), and nobody ever a 5xx. Cookie sessions without the CSRF token, with or without a
made-up Bearer header, get 400 on every unsafe method.
"""

from __future__ import annotations

import pytest
from werkzeug.routing import AnyConverter, IntegerConverter, Rule

pytestmark = pytest.mark.slow

PUBLIC = None  # anyone, logged in or not
ANNOTATORS = frozenset({"annotator", "admin"})
CONSOLE = frozenset({"operator", "admin"})
ADMINS = frozenset({"admin"})
EVERYONE = frozenset({"annotator", "operator", "admin"})

# endpoint -> the roles that may call it (PUBLIC: no login needed)
ACCESS: dict[str, frozenset[str] | None] = {
    "index": PUBLIC,
    "static": PUBLIC,
    "auth.login": PUBLIC,
    "auth.logout": PUBLIC,
    "annotate.index": ANNOTATORS,
    "api.whoami": EVERYONE,
    "api.progress_view": ANNOTATORS,
    "api.lease": ANNOTATORS,
    "api.heartbeat": ANNOTATORS,
    "api.skip": ANNOTATORS,
    "api.sample": ANNOTATORS,
    "api.submit": ANNOTATORS,
    "api.view_state": ANNOTATORS,
    "annotate.view_changes": ANNOTATORS,
    "annotate.release": ANNOTATORS,
    "api.view_update": ANNOTATORS,
    "api.check": ANNOTATORS,
    "sim_api.sample": ANNOTATORS,
    "operate.index": CONSOLE,
    "operate.start": CONSOLE,
    "operate.round_page": CONSOLE,
    "operate.change": CONSOLE,
    "checkpoints.index": CONSOLE,
    "checkpoints.change": CONSOLE,
    "checkpoints.train_now": CONSOLE,
    "dashboard.index": CONSOLE,
    "dashboard.plot": CONSOLE,
    "export_views.round_mcap": CONSOLE,
    "exam.index": ADMINS,
    "exam.mark": ADMINS,
    "exam.unmark": ADMINS,
    "exam.overlap": ADMINS,
}

IDENTITIES = ["anonymous", "annotator cookie", "annotator token", "operator cookie", "operator token",
              "admin cookie", "admin token", "revoked token", "disabled cookie", "disabled token"]
UNSAFE = {"POST", "PUT", "PATCH", "DELETE"}


def _sample_path(rule: Rule) -> str:
    """The rule's URL with a plausible value for each argument (ids of rows that exist)."""
    values = {}
    for name, converter in rule._converters.items():
        if isinstance(converter, AnyConverter):
            values[name] = sorted(converter.items)[0]
        elif isinstance(converter, IntegerConverter):
            values[name] = 1
        else:
            values[name] = "annotate.js" if rule.endpoint == "static" else "x"
    return rule.build(values, append_unknown=False)[1]


def routes(app) -> list[tuple[str, str, str]]:
    """(endpoint, method, path) of every route; logout last, since it ends the caller's session."""
    found = [(rule.endpoint, method, _sample_path(rule))
             for rule in app.url_map.iter_rules() for method in sorted(rule.methods - {"HEAD", "OPTIONS"})]
    return sorted(found, key=lambda route: (route[0] == "auth.logout", route))


def expected(endpoint: str, role: str | None) -> str:
    allowed = ACCESS[endpoint]
    if allowed is PUBLIC:
        return "allowed"
    if role is None:
        return "401"
    return "allowed" if role in allowed else "403"


def answer(status: int) -> str:
    return str(status) if status in (401, 403) or status >= 500 else "allowed"


def test_every_route_is_in_the_table(world):
    missing = sorted({endpoint for endpoint, _, _ in routes(world.app)} - set(ACCESS))
    assert not missing, f"new routes: write who may call them into ACCESS: {missing}"
    stale = sorted(set(ACCESS) - {endpoint for endpoint, _, _ in routes(world.app)})
    assert not stale, f"ACCESS names routes that are gone: {stale}"


@pytest.mark.parametrize("identity", IDENTITIES)
def test_the_authorisation_matrix(world, identity):
    caller = world.identities[identity]
    wrong = []
    for endpoint, method, path in routes(world.app):
        if endpoint not in ACCESS:
            continue  # reported by test_every_route_is_in_the_table
        response = caller.open(method, path, json={} if method in UNSAFE else None)
        want, got = expected(endpoint, caller.role), answer(response.status_code)
        if want != got:
            wrong.append(f"{method} {path} ({endpoint}): expected {want}, got {response.status_code} "
                         f"{response.get_data(as_text=True)[:120]!r}")
    assert not wrong, f"{identity}:\n" + "\n".join(wrong)


@pytest.mark.parametrize("extra", [{}, {"Authorization": "Bearer junk"}], ids=["plain", "junk bearer"])
def test_cookie_sessions_without_csrf_token_are_refused(world, extra):
    caller = world.identities["admin cookie"]
    wrong = []
    for endpoint, method, path in routes(world.app):
        if method not in UNSAFE:
            continue
        response = caller.client.open(path, method=method, json={}, headers={"Accept": "application/json", **extra})
        if response.status_code != 400 or "CSRF" not in response.get_json()["error"]:
            wrong.append(f"{method} {path}: {response.status_code} {response.get_data(as_text=True)[:120]!r}")
    assert not wrong, "\n".join(wrong)
