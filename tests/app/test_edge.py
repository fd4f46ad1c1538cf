"""The edge's JSON checks (``app.edge``) on hostile input: they run before anyone logs in, so
each must take time linear in the body (issue 29: an unclosed string of escaped quotes took
quadratic time in ``json_depth``, 18 s for 64 kB), and they must still count depth exactly.
"""

from __future__ import annotations

import gc
import json
import time
from collections.abc import Callable

import pytest
from werkzeug.exceptions import HTTPException

from app import MAX_BODY_BYTES
from app.edge import MAX_JSON_DEPTH, Malformed, Refused, json_depth, parse_strict_json

# bodies built to make a scanner backtrack, rescan or recurse; n is about their length
HOSTILE: dict[str, Callable[[int], str]] = {
    "an unclosed string of escaped quotes": lambda n: '"' + '\\"' * (n // 2),
    "escaped quotes with no opening quote": lambda n: '\\"' * (n // 2),
    "an unclosed string of backslashes": lambda n: '"' + "\\" * n,
    "escaped backslashes in an unclosed string": lambda n: '["' + "\\\\" * (n // 2),
    "a closed string of escaped quotes": lambda n: '{"a": "' + '\\"' * (n // 2) + '"}',
    "brackets in an unclosed string": lambda n: '"' + "[" * n,
    "deep arrays": lambda n: "[" * n,
    "deep objects": lambda n: '{"a":' * (n // 5),
    "many shallow arrays": lambda n: "[" + "[]," * (n // 3) + "[]]",
    "brackets in many strings": lambda n: '{"a": [' + '"[{",' * (n // 5) + '"x"]}',
}
SMALL, LARGE = 64 * 1024, 256 * 1024  # above the timer's noise, 4x apart


def check(text: str) -> None:
    """What the edge does with a body: parse it under its rules, refused or not."""
    try:
        parse_strict_json(text)
    except HTTPException:
        pass


def fastest(text: str, runs: int = 3) -> float:
    """The best of ``runs`` timings of ``check``, without the cyclic garbage collector: a full
    collection that a parse happens to trigger walks every object alive in the process (pytest's
    too), which says nothing about how the checks scale."""
    best = float("inf")
    gc.disable()
    try:
        for _ in range(runs):
            started = time.perf_counter()
            check(text)
            best = min(best, time.perf_counter() - started)
    finally:
        gc.enable()
    return best


@pytest.mark.parametrize("case", list(HOSTILE))
def test_the_json_checks_take_linear_time_on_hostile_bodies(case):
    make = HOSTILE[case]
    # first a 16 kB body on its own: the quadratic scan took 1.2 s here, the linear one 0.3 ms
    started = time.perf_counter()
    check(make(16 * 1024))
    first = time.perf_counter() - started
    assert first < 0.05, f"{first:.3f} s for 16 kB of {case}"
    small, large = fastest(make(SMALL)), fastest(make(LARGE))
    # linear: 4x the body costs about 4x the time (quadratic would be 16x); 2 ms for noise
    assert large < 8 * small + 0.002, f"{case}: {small * 1e3:.2f} ms for 64 kB, {large * 1e3:.2f} ms for 256 kB"


@pytest.mark.parametrize(
    ("text", "depth"),
    [
        ("{}", 1),
        ('{"a": [1, {"b": []}]}', 4),
        ('["]]]", "[[[["]', 1),  # brackets in strings do not count
        ('["\\"[", ["x"]]', 2),  # an escaped quote does not end the string
        ('["\\\\", ["x"]]', 2),  # an escaped backslash does not escape the quote after it
        ('["\\\\\\"[[", []]', 2),  # \\ then \" : still inside the string
        ('[[["a', 3),  # an unclosed string: the brackets before it count, it runs to the end
        ('[["a\\', 2),  # ... also when it ends in a lone backslash
        ('"' + '\\"' * 1000 + "[[[", 0),  # everything after an unclosed quote is in the string
        ('"a" [[ "b" ]]', 2),
        ("", 0),
    ],
)
def test_json_depth_counts_what_the_parser_would_nest(text, depth):
    assert json_depth(text) == depth


def test_json_depth_agrees_with_the_parser_on_documents_with_tricky_strings():
    strings = ["", "[", "]", "{", "\\", '"', '\\"[', "a\\\\", "\u00e9[", "\n{"]
    document: object = {"leaf": strings}
    for level in range(12):
        document = {f"k{level}": [document, strings[level % len(strings)]], "s": "][}{"}
    text = json.dumps(document)

    def nesting(value: object) -> int:
        if isinstance(value, dict):
            return 1 + max((nesting(item) for item in value.values()), default=0)
        if isinstance(value, list):
            return 1 + max((nesting(item) for item in value), default=0)
        return 0

    assert json_depth(text) == nesting(json.loads(text)) == 26


def test_json_depth_stops_at_the_first_bracket_too_deep():
    assert json_depth("[" * 10_000, stop_above=MAX_JSON_DEPTH) == MAX_JSON_DEPTH + 1
    assert json_depth("[" * 10_000) == 10_000


@pytest.mark.parametrize(
    ("text", "error", "message"),
    [
        ('"' + '\\"' * 32_000, Malformed, "not valid JSON"),
        ('{"a": "' + "\\" * 9_999, Malformed, "not valid JSON"),
        ("[" * 100_000, Malformed, "nested more than 32 levels"),
        ('{"a":' * 1_000 + "1" + "}" * 1_000, Malformed, "nested more than 32 levels"),
        ("[" * 32 + "]" * 32, Refused, "send a JSON object"),
        ('{"a": "' + '\\"' * 32_000 + '"}', None, None),
    ],
)
def test_parse_strict_json_refuses_hostile_bodies_with_a_4xx(text, error, message):
    if error is None:
        assert parse_strict_json(text) == {"a": '"' * 32_000}
        return
    with pytest.raises(error, match=message) as refused:
        parse_strict_json(text)
    assert 400 <= refused.value.code < 500


def test_the_body_limit_holds_the_largest_answer_twice_over():
    """The largest legitimate body, an answer with all the comparisons its payload allows and
    17-digit coordinates, fits twice in MAX_BODY_BYTES; so the limit refuses only what no page
    sends, and bounds the work the edge does for anyone."""
    point = [-0.12345678901234568, -1.2345678901234567e-05, 0.12345678901234568]
    pair = {"xyz": [point, point], "candidates": [63, 62]}
    comparison = {"first": pair, "second": pair, "label": "second_better", "shown_first": "second",
                  "source": "best_vs_all"}
    answer = {"action": "fling", "action_points": [point, point], "comparisons": [comparison] * 256,
              "best_vs_all": True, "seconds_spent": 1234.5678901234567, "invalid_reason": "\u00e9" * 2000}
    body = json.dumps({"token": "t" * 128, "idempotency_key": "k" * 128, "annotation": answer}).encode()
    assert 2 * len(body) < MAX_BODY_BYTES
    assert parse_strict_json(body.decode())["annotation"]["comparisons"][0] == comparison
