"""The request's edge: what every request must look like before any view or the store sees it.

One place refuses malformed input with a 4xx JSON error (``app.errors``): 400 for a body that
does not parse, 422 for a value out of bounds (as the store's InvalidInput). So no view has to
repeat these checks, and no malformed value reaches the database, where it used to be a 500:

- ids in paths are ``<int:...>`` with a 32-bit upper bound (the database's INTEGER): a larger
  id matches no route, so it is a 404 like any other unknown id;
- numbers must fit in 32 bits wherever they come from: JSON integers, and digit strings in
  forms, query strings and JSON (forms send numbers as text, and the views parse "123" the
  same as 123), except in the free-text fields (``FREE_TEXT_FIELDS``: passwords, tokens, keys);
- a JSON body is an object (every endpoint takes its fields as keys; Flask-WTF raised
  TypeError on a bare ``true``), nests at most ``MAX_JSON_DEPTH`` deep (Python's parser
  recurses and raised RecursionError at about 1,000), holds only finite numbers, and the
  fields the store bounds (``FIELD_MAX_LENGTH``) are checked for length;
- no text anywhere (path, query, form, JSON keys and values) may contain a NUL character,
  which PostgreSQL cannot store;
- the body size is bounded by Flask's ``MAX_CONTENT_LENGTH`` (413; ``app.MAX_BODY_BYTES``).

These checks run before authentication, on whatever anyone sends, so each takes time linear in
the request (no pattern that can backtrack; see below) and the body size bounds them all.

The JSON body is parsed here once more under these rules; views then read it with
``request.get_json`` as usual, so the edge and the views agree on what was sent.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable
from typing import Any

from flask import Flask, request
from werkzeug.exceptions import BadRequest, UnprocessableEntity
from werkzeug.routing import IntegerConverter, Map

INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
MAX_JSON_DEPTH = 32
# string fields whose length the store bounds (its columns or its own checks)
FIELD_MAX_LENGTH = {"idempotency_key": 128, "token": 128, "view": 64}
# fields whose text is never a number, however it looks: a password made of digits is still a password
FREE_TEXT_FIELDS = frozenset({"password", "csrf_token", "username", "token", "idempotency_key", "invalid_reason",
                              "name", "view", "label"})
# Every pattern below runs on what anyone sends before logging in, so each must take time linear
# in its input. Possessive quantifiers (*+, ++) never give back what they matched, so a pattern
# cannot backtrack; where a match attempt might fail, it fails at once.
_DIGITS = re.compile(r"\s*+[-+]?\d++\s*+\Z")  # used with match(): anchored at the start
# A JSON string literal, or a bracket outside one. The closing quote is optional, so once a
# quote opens a string the match cannot fail: an unclosed string runs to the end of the text
# (the parser refuses it) and is scanned once. With the quote required, every escaped quote
# inside an unclosed string started a new attempt that scanned to the end: quadratic time
# (a 64 kB body of \" took 18 s).
_JSON_TOKENS = re.compile(r'"[^"\\]*+(?:\\.[^"\\]*+)*+"?|[\[\]{}]', re.DOTALL)


class Refused(UnprocessableEntity):
    """A value the edge refuses (422, as the store's InvalidInput). Not a ValueError, so
    ``get_json(silent=True)`` in a view cannot swallow it."""


class Malformed(BadRequest):
    """A body that is not well-formed JSON, or nested too deep to parse safely (400)."""


class Int32Converter(IntegerConverter):
    """``<int:...>`` as before, but only up to the database's 32-bit INTEGER."""

    def __init__(self, url_map: Map, fixed_digits: int = 0, min: int | None = None,  # noqa: A002
                 max: int | None = INT32_MAX, signed: bool = False) -> None:  # noqa: A002
        super().__init__(url_map, fixed_digits=fixed_digits, min=min, max=max, signed=signed)


def _checked_int(literal: str) -> int:
    # Python refuses int() of over 4,300 digits with ValueError; anything past 11 is too big anyway
    value = int(literal) if len(literal) <= 12 else INT32_MAX + 1
    if not INT32_MIN <= value <= INT32_MAX:
        raise Refused(f"integer {literal[:20]}{'...' if len(literal) > 20 else ''} is outside -2^31..2^31-1")
    return value


def _checked_float(literal: str) -> float:
    value = float(literal)
    if not math.isfinite(value):
        raise Refused(f"number {literal[:20]} is non-finite; send finite numbers only")
    return value


def _no_constant(name: str) -> float:
    raise Refused(f"{name} is non-finite; send finite numbers only")


def json_depth(text: str, stop_above: int | None = None) -> int:
    """How deep the arrays and objects of a JSON text nest (brackets inside strings ignored;
    an unclosed string runs to the end). Linear time: each character is scanned once. With
    ``stop_above``, the scan stops at the first bracket deeper than that (the depth returned)."""
    depth = deepest = 0
    for token in _JSON_TOKENS.finditer(text):
        char = token.group()
        if char in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if stop_above is not None and deepest > stop_above:
                    break
        elif char in "]}":
            depth -= 1
    return deepest


def _texts(value: Any, key: str | None = None) -> Iterable[tuple[str | None, str]]:
    """(the key it is under, text) for every key and string in a parsed JSON document; list
    items are under their list's key. The document's depth is already bounded."""
    if isinstance(value, str):
        yield key, value
    elif isinstance(value, dict):
        for name, item in value.items():
            yield None, name
            yield from _texts(item, name)
    elif isinstance(value, list):
        for item in value:
            yield from _texts(item, key)


def _check_text(values: Iterable[str], where: str) -> None:
    if any("\x00" in value for value in values):
        raise Refused(f"the {where} contains a NUL character")


def parse_strict_json(text: str) -> Any:
    """Parse a JSON body under the edge's rules; ``Refused`` says what is wrong."""
    if json_depth(text, stop_above=MAX_JSON_DEPTH) > MAX_JSON_DEPTH:
        raise Malformed(f"the JSON body is nested more than {MAX_JSON_DEPTH} levels deep")
    try:
        body = json.loads(text, parse_int=_checked_int, parse_float=_checked_float, parse_constant=_no_constant)
    except ValueError as error:
        raise Malformed(f"the body is not valid JSON: {error}") from None
    if not isinstance(body, dict):
        raise Refused("send a JSON object, with the fields as its keys")
    _check_fields(_texts(body), "JSON body")
    for field, limit in FIELD_MAX_LENGTH.items():
        value = body.get(field)
        if isinstance(value, str) and len(value) > limit:
            raise Refused(f"{field!r} is longer than {limit} characters")
    return body


def _check_fields(fields: Iterable[tuple[str | None, str]], where: str) -> None:
    """(field name, text) pairs: no NUL, and a digit string outside the free-text fields is
    a number that fits in 32 bits."""
    for name, value in fields:
        _check_text((name or "", value), where)
        if name not in FREE_TEXT_FIELDS and _DIGITS.match(value):
            _checked_int(value.strip())


def check_request() -> None:
    """The edge's checks for the current request (a ``before_request`` hook)."""
    _check_text([request.path], "URL")
    _check_fields(request.args.items(multi=True), "query string")
    if request.method in {"GET", "HEAD", "OPTIONS"}:
        return
    if request.is_json:
        data = request.get_data(cache=True)
        if data:
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError:
                raise Malformed("the JSON body is not UTF-8") from None
            parse_strict_json(text)
    elif request.mimetype in {"application/x-www-form-urlencoded", "multipart/form-data"}:
        _check_fields(request.form.items(multi=True), "form")


def init_app(app: Flask) -> None:
    """Install the edge; call before any route is added, so every ``<int:>`` is bounded."""
    app.url_map.converters["int"] = Int32Converter
    app.before_request(check_request)
