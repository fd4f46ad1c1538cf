"""Property-based fuzz (hypothesis, with its shrinking) of every JSON endpoint (every route under
/api/, read from the app's url_map, so a new one is fuzzed by itself) and form:
wrong types, unknown and missing fields, huge and deep bodies, out-of-range indices and ids,
NaN / inf coordinates, NUL bytes, own, foreign, expired and made-up lease tokens, missing CSRF.

Two properties per request: the answer is never a 5xx, and a refused request (4xx) leaves the
database as it was: every row of every table compared before and after (api_tokens.last_used_at,
which any authenticated call may refresh, and login_throttles, which a refused login is meant
to write, aside). Runs on SQLite and on PostgreSQL, where out-of-range integers and NUL bytes
used to turn into 500s. ``FOLDLOOP_RELIABILITY_SCALE`` multiplies the number of requests.
"""

from __future__ import annotations

import datetime as dt
import json
import re
from collections import Counter
from typing import Any
from urllib.parse import quote

import pytest
from reliability.world import World, scaled, snapshot
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sqlalchemy import update

from store.models import Lease, utcnow

pytestmark = pytest.mark.slow

EXAMPLES_PER_GROUP = 30  # requests per endpoint group and database at scale 1 (CI); the full runs multiply it
EXAMPLES_PER_ROUTE = 8  # requests per JSON route and database at scale 1 (CI)
TALLY: Counter[str] = Counter()

# --- values --------------------------------------------------------------------------------

nasty_text = st.sampled_from(["", " ", "\x00", "a\x00b", "😀" * 10, "x" * 5000, "<script>", "' OR 1=1 --",
                              "2147483648", "-2147483649", "99999999999999999999", "1e309", "NaN", "null"])
numbers = st.one_of(st.integers(-(2**70), 2**70), st.sampled_from([0, -1, 2**31 - 1, 2**31, -(2**31) - 1, 2**63]),
                    st.floats(allow_nan=True, allow_infinity=True))
leaf = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=30), nasty_text)
json_value = st.recursive(leaf, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner,
                                                                                               max_size=4), max_leaves=10)
path_values = st.sampled_from(["x", "a" * 300, "0", "2147483648", "%00", "..", "%2F"]) | st.text(
    st.characters(blacklist_categories=("Cs",), blacklist_characters="/?#"), min_size=1, max_size=20)
arrays_query = st.sampled_from(["xyz,rgb", "", "xyz", "nope", "xyz,\x00", "sim_state,xyz,nocs,vertex", "image"]) | st.text(
    max_size=20)
point = st.lists(numbers | st.sampled_from([0.0, 0.1, -0.1]), min_size=0, max_size=4)
pair = st.fixed_dictionaries({}, optional={"xyz": st.lists(point, max_size=3) | json_value,
                                           "candidates": st.lists(numbers, max_size=3) | json_value})
comparison = st.fixed_dictionaries({}, optional={
    "first": pair | json_value, "second": pair | json_value,
    "label": st.sampled_from(["first", "second", "equal", "cant_tell", "bogus"]) | json_value,
    "shown_first": st.sampled_from(["first", "second", "third"]), "source": st.sampled_from(["ranking", "best_vs_all", "x"]),
})
annotation_actions = st.sampled_from(["fling", "drag", "pick_and_place", "fold1", "fold2", "invalid", "done",
                                      "nope"]) | json_value
annotation = st.fixed_dictionaries({}, optional={
    "action": annotation_actions,
    "action_points": st.lists(point, max_size=5) | json_value,
    "invalid_reason": st.text(max_size=50) | nasty_text | json_value,
    "comparisons": st.lists(comparison, max_size=3) | json_value,
    "best_vs_all": st.booleans() | json_value,
    "seconds_spent": numbers | json_value,
})


def body_of(fields: dict[str, st.SearchStrategy]) -> st.SearchStrategy[Any]:
    """An endpoint's JSON body: its own fields (any of them missing), plus unknown ones; or
    any JSON value at all."""
    known = st.fixed_dictionaries({}, optional=fields)
    extra = st.dictionaries(st.text(max_size=10), json_value, max_size=2)
    return st.one_of(st.builds(lambda a, b: {**b, **a}, known, extra), json_value)


def form_of(fields: list[str]) -> st.SearchStrategy[dict[str, str]]:
    value = st.text(max_size=30) | nasty_text | numbers.map(str)
    return st.dictionaries(st.sampled_from(fields), value, max_size=len(fields))


# --- tokens --------------------------------------------------------------------------------

TOKEN_KINDS = ["own", "foreign", "expired", "made up", "none"]


def lease_token(world: World, kind: str) -> str | None:
    """A lease token of the given kind, taken just before the request (a live lease of the
    caller, someone else's, one past its expiry) or a made-up one."""
    client = world.identities["annotator token"]
    if kind == "made up":
        return "made-up-token"
    if kind == "none":
        return None
    who = world.identities["admin token"] if kind == "foreign" else client
    reply = who.open("POST", "/api/lease", json={}).get_json() or {}
    grant = reply.get("lease")
    if grant is None:
        return "queue-empty"
    if kind == "expired":
        with world.db.transaction() as session:
            session.execute(update(Lease).where(Lease.id == grant["lease_id"])
                            .values(expires_at=utcnow() - dt.timedelta(seconds=1)))
    return grant["token"]


# --- the properties ---------------------------------------------------------------------------


def check(world: World, method: str, path: str, identity: str, **kwargs: Any) -> int:
    """Send one request; assert no 5xx and, for a refusal, no write."""
    before = snapshot(world.db)
    response = world.identities[identity].open(method, path, **kwargs)
    status = response.status_code
    TALLY["requests"] += 1
    TALLY[f"{status // 100}xx"] += 1
    assert status < 500, f"{method} {path} -> {status}: {response.get_data(as_text=True)[:300]}"
    if status >= 400:
        after = snapshot(world.db)
        changed = {table for table in before if before[table] != after[table]}
        assert not changed, f"{method} {path} -> {status} but wrote to {sorted(changed)}"
    return status


FUZZ = settings(max_examples=scaled(EXAMPLES_PER_GROUP), deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large])
FUZZ_PER_ROUTE = settings(FUZZ, max_examples=scaled(EXAMPLES_PER_ROUTE))


# the fields each JSON endpoint reads, so the fuzz sends them (any of them missing) beside
# unknown ones; ``token`` is a lease token of a drawn kind. A JSON route missing here is fuzzed
# all the same (unknown fields, any JSON, any query), so a new route is covered by itself.
def endpoint_fields(token: st.SearchStrategy[Any]) -> dict[str, dict[str, st.SearchStrategy[Any]]]:
    return {
        "api.lease": {"view": json_value | nasty_text, "idempotency_key": json_value | nasty_text},
        "api.heartbeat": {"token": token},
        "api.skip": {"token": token, "reason": st.sampled_from(["cant_judge", "bad_cloud", "nope"]) | json_value},
        "api.submit": {"token": token, "idempotency_key": json_value | nasty_text | st.text(min_size=1, max_size=8),
                       "annotation": annotation | json_value},
        "api.check": {"token": token, "action": annotation_actions,
                      "points": st.lists(point, max_size=5) | json_value},
        "api.view_update": {"token": token, "overlay": json_value},
    }


def json_routes(app) -> list[tuple[str, str, str]]:
    """(endpoint, method, rule) of every route under /api/, from the app's url_map."""
    return sorted((rule.endpoint, method, rule.rule) for rule in app.url_map.iter_rules()
                  if rule.rule.startswith("/api/") for method in rule.methods - {"HEAD", "OPTIONS"})


def test_every_json_route_is_fuzzed(world):
    """The routes the fuzz below walks: the checks and the simulator's sample among them."""
    walked = {endpoint for endpoint, _, _ in json_routes(world.app)}
    assert {"api.check", "sim_api.sample", "api.submit", "api.view_update"} <= walked
    assert set(endpoint_fields(st.none())) <= walked, "endpoint_fields names a route that is gone"


def test_json_endpoints(any_world):
    """Every JSON route (``json_routes``), each with its own run of drawn requests: GETs with
    drawn query strings and lease-token headers, POSTs with drawn bodies."""
    world = any_world
    for endpoint, method, rule in json_routes(world.app):

        @FUZZ_PER_ROUTE
        @given(data=st.data())
        def fuzz(data: st.DataObject) -> None:
            token = lease_token(world, data.draw(st.sampled_from(TOKEN_KINDS)))
            identity = data.draw(st.sampled_from(["annotator token", "annotator token", "annotator cookie",
                                                  "operator token"]))
            path = re.sub(r"<[^>]+>", lambda _: quote(data.draw(path_values), safe="%"), rule)
            headers = {"X-Lease-Token": token} if token is not None else {}
            if method == "GET":
                query = data.draw(st.fixed_dictionaries({}, optional={"arrays": arrays_query}) | st.dictionaries(
                    st.text(max_size=10), st.text(max_size=20) | nasty_text, max_size=2))
                check(world, method, path, identity, query_string=query, headers=headers)
                return
            fields = endpoint_fields(st.just(token) if token is not None else json_value).get(endpoint, {})
            body = data.draw(body_of(fields))
            check(world, method, path, identity, data=json.dumps(body), content_type="application/json",
                  headers=headers)

        fuzz()
        TALLY[f"route {method} {rule}"] += 1


@FUZZ
@given(data=st.data())
def test_console_forms_and_json(any_world, data):
    world = any_world
    target = data.draw(st.sampled_from(["start", "change", "checkpoint", "mark", "unmark", "overlap", "login"]))
    as_json = data.draw(st.booleans())
    identity = data.draw(st.sampled_from(["admin token", "admin cookie", "operator cookie", "anonymous"]))
    number = data.draw(numbers.filter(lambda n: isinstance(n, int)).map(abs) | st.sampled_from([1, 2]))
    path, fields = {
        "start": ("/operate/rounds", ["name", "category", "garment_ids", "episodes", "checkpoint", "exploration_rate",
                                      "backend", "policy"]),
        "change": (f"/operate/rounds/{number}/" + data.draw(st.sampled_from(["pause", "resume", "abort"])), []),
        "checkpoint": (f"/checkpoints/{number}/" + data.draw(st.sampled_from(["publish", "make-current", "retire",
                                                                               "reject"])), []),
        "mark": ("/exam/gold", ["sample_id", "annotation_id"]),
        "unmark": (f"/exam/gold/{number}/unmark", []),
        "overlap": ("/exam/overlap", ["fraction", "annotators", "seed"]),
        "login": ("/auth/login", ["username", "password", "csrf_token"]),
    }[target]
    if as_json:
        body = data.draw(body_of({name: json_value | nasty_text for name in fields}))
        check(world, "POST", path, identity, data=json.dumps(body), content_type="application/json")
    else:
        check(world, "POST", path, identity, data=data.draw(form_of(fields or ["x"])))


@FUZZ
@given(raw=st.one_of(
    st.integers(1, 100_000).map(lambda depth: "[" * depth + "]" * depth),
    st.integers(1, 50_000).map(lambda depth: '{"a":' * depth + "1" + "}" * depth),
    st.binary(max_size=200).map(lambda b: b.decode("latin-1")),
    st.sampled_from(['{"token": "x', "NaN", "[1e999]", '{"token": "\\u0000"}', '"\\ud800"', "\ufeff{}"]),
    st.integers(2, 3).map(lambda mb: '{"token": "' + "x" * (mb * 1024 * 1024) + '"}'),
), path=st.sampled_from(["/api/lease", "/api/submit", "/api/heartbeat", "/api/check", "/api/skip", "/operate/rounds",
                         "/exam/gold"]))
def test_raw_bodies(any_world, raw, path):
    check(any_world, "POST", path, "admin token", data=raw.encode("utf-8", "surrogatepass"),
          content_type="application/json")


def test_zz_tally():
    """Print what the fuzz sent and got (run with -s to see it)."""
    print(f"\nfuzz tally: {dict(TALLY)}")
