"""The 422 handler and the JSON body parse never answer 500 to bad input (issue 13, item 6).

Before: the handler echoed the rejected input back as it was, and the encoder failed on NaN,
Infinity, 1e999, a lone surrogate, and (``_plain`` recursing once per level) a value nested
hundreds of levels deep. Here: hypothesis feeds the handler arbitrary inputs and locations,
and the app arbitrary hostile bodies, and every answer is a 4xx with a field path.
"""

from __future__ import annotations

import json
from typing import Any

import pytest
from fastapi.responses import JSONResponse
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server.api.errors import validation_detail
from server.api.limits import MAX_JSON_KEYS, parse_json_body
from server.schemas.common import in_words, pattern_words
from tests.server.conftest import PATIENT, Api

# Text with everything, lone surrogates (category Cs) included.
_text = st.text(st.characters(codec=None, exclude_categories=()), max_size=300)
_scalar = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(allow_nan=True, allow_infinity=True),
    _text,
)
_value = st.recursive(
    _scalar,
    lambda inner: st.lists(inner, max_size=30) | st.dictionaries(_text, inner, max_size=30),
    max_leaves=200,
)


def _nested(depth: int, leaf: Any = 1) -> Any:
    value = leaf
    for i in range(depth):
        value = [value] if i % 2 else {"a": value}
    return value


_deep = st.builds(_nested, st.integers(min_value=100, max_value=950), _scalar)
_loc = st.lists(st.one_of(st.integers(), _text), min_size=1, max_size=6)


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    errors=st.lists(
        st.fixed_dictionaries(
            {"loc": _loc, "msg": _text, "type": _text, "input": _value | _deep},
            optional={"ctx": st.dictionaries(_text, _value, max_size=4)},
        ),
        min_size=1,
        max_size=150,
    )
)
def test_any_rejected_input_makes_a_small_encodable_422(errors: list[dict[str, Any]]) -> None:
    detail = validation_detail(errors)
    body = bytes(JSONResponse(status_code=422, content={"detail": detail}).body)  # raised before
    assert json.loads(body)["detail"][0]["field"] == ".".join(map(str, detail[0]["loc"]))
    assert len(detail) <= 101
    assert len(body) < 40_000 * len(detail)


def test_an_input_nested_950_levels_is_echoed_shallow() -> None:
    detail = validation_detail([{"loc": ("body", "x"), "msg": "m", "type": "t",
                                 "input": _nested(950)}])  # fmt: skip
    body = bytes(JSONResponse(content={"detail": detail}).body)
    assert body.count(b"[") + body.count(b"{") < 20


# ---- whole requests ------------------------------------------------------------------------

_HOSTILE_NUMBERS = ["NaN", "Infinity", "-Infinity", "1e999", "-1e999", "1" + "0" * 400]
_FIELDS_NUMERIC = ["birth_year", "body_mass_kg", "height_m"]
_FIELDS_TEXT = ["code", "diagnosis", "sex", "affected_side"]
_SURROGATES = ["\\ud800", "\\udfff", "a\\ud83d", "\\ude00b", "x" * 50 + "\\udbff"]


def _body(field: str, raw: str) -> bytes:
    """The patient body with ``field``'s value replaced by ``raw`` JSON text."""
    marker = "\u2603marker\u2603"
    text = json.dumps({**PATIENT, "code": "H-1", field: marker})
    return text.replace(json.dumps(marker), raw).encode()


def _post(api: Api, body: bytes) -> Any:
    headers = {**api.as_role("clinician"), "Content-Type": "application/json"}
    return api.client.post("/api/v1/patients", content=body, headers=headers)


@pytest.fixture
def hapi(api: Api) -> Api:
    api.as_role("clinician")
    return api


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    case=st.one_of(
        st.tuples(st.sampled_from(_FIELDS_NUMERIC), st.sampled_from(_HOSTILE_NUMBERS)),
        st.tuples(st.sampled_from(_FIELDS_TEXT), st.sampled_from(_SURROGATES).map(json.dumps)),
        st.tuples(
            st.sampled_from(_FIELDS_NUMERIC + _FIELDS_TEXT),
            st.integers(min_value=500, max_value=950).map(lambda d: "[" * d + "]" * d),
        ),
    )
)
def test_hostile_values_get_a_422_at_their_field(hapi: Api, case: tuple[str, str]) -> None:
    field, raw = case
    raw = raw.replace('"\\\\u', '"\\u').replace("\\\\u", "\\u")  # json.dumps of an escape
    r = _post(hapi, _body(field, raw))
    assert r.status_code == 422, (field, raw[:40], r.status_code, r.text[:300])
    fields = [item["field"] for item in r.json()["detail"]]
    assert f"body.{field}" in fields, (raw[:40], fields)


def test_nan_in_a_list_of_floats_is_refused_at_its_index(hapi: Api) -> None:
    """A list without bounds on its numbers (the passive range of motion) took NaN before."""
    rom = '[{"min_deg": -5, "max_deg": NaN}]'
    r = _post(hapi, _body("passive_rom_deg", rom))
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["field"] == "body.passive_rom_deg.0.max_deg"
    assert r.json()["detail"][0]["type"] == "finite_number"


def test_nesting_beyond_the_parser_and_broken_json_are_422_on_the_body(hapi: Api) -> None:
    for raw in ("[" * 5000 + "]" * 5000, "-NaN", "{" * 100_000, '{"code": "x", ', "\xff\xfe{}"):
        r = _post(hapi, raw.encode("latin-1"))
        assert r.status_code == 422, (raw[:20], r.text[:200])
        assert r.json()["detail"][0]["field"].startswith("body")


def test_a_body_with_too_many_keys_is_refused_before_it_is_parsed() -> None:
    keys = {f"k{i}": 0 for i in range(MAX_JSON_KEYS + 1)}
    with pytest.raises(Exception) as caught:
        parse_json_body(json.dumps(keys).encode())
    assert caught.value.errors()[0]["type"] == "json_too_large"  # type: ignore[attr-defined]
    assert parse_json_body(json.dumps({f"k{i}": 0 for i in range(100)}).encode())["k99"] == 0


def test_a_valid_pair_of_surrogates_is_a_character(hapi: Api) -> None:
    r = _post(hapi, _body("diagnosis", '"stroke \\ud83d\\ude00"'))
    assert r.status_code == 201, r.text
    assert r.json()["diagnosis"] == "stroke \U0001f600"


# ---- patterns in words ---------------------------------------------------------------------


def _patterns(node: Any) -> set[str]:
    """Every ``pattern`` of a JSON schema document."""
    if isinstance(node, list):
        return set().union(*map(_patterns, node)) if node else set()
    if not isinstance(node, dict):
        return set()
    found = {node["pattern"]} if isinstance(node.get("pattern"), str) else set()
    return found.union(*map(_patterns, node.values()))


def test_every_pattern_of_the_api_is_described_in_words(hapi: Api) -> None:
    doc = hapi.client.get("/openapi.json")
    assert doc.status_code == 200, doc.text[:200]
    patterns = _patterns(doc.json())
    assert len(patterns) >= 9, patterns  # name, user name, protocol name, texts, filter, step
    assert {p for p in patterns if pattern_words(p) is None} == set()


def test_a_query_a_path_and_a_body_say_their_pattern_in_words(hapi: Api) -> None:
    r = hapi.client.get("/api/v1/audit?username=dr%20smith", headers=hapi.as_role("clinician"))
    assert r.status_code == 422, r.text
    (item,) = r.json()["detail"]
    assert item["field"] == "query.username" and item["input"] == "dr smith"
    allowed = "only letters A-Z or a-z, digits, '.', '_', ':' or '-'"
    assert item["msg"] == f"not valid; allowed: {allowed}"
    ids = "00000000-0000-4000-8000-000000000000"
    r = hapi.client.post(
        f"/api/v1/sessions/{ids}/checklists/{ids}/steps/Bad-Key/skip",
        json={"reason": "a\tb"},
        headers=hapi.as_role("clinician"),
    )
    assert r.status_code == 422, r.text
    said = {item["field"]: item["msg"] for item in r.json()["detail"]}
    assert said == {
        "path.step_key": "not valid; allowed: 1-40 characters: lower-case letters a-z or '_'",
        "body.reason": "not valid; allowed: one line of text, not only spaces, without a tab "
        "or other control character",
    }
    assert "should match pattern" not in r.text


def test_a_pattern_without_words_keeps_its_message_and_one_pattern_has_one_description() -> None:
    err = {"loc": ("body", "x"), "type": "string_pattern_mismatch", "input": "?"}
    unknown = {**err, "msg": "String should match pattern '^x$'", "ctx": {"pattern": "^x$"}}
    assert validation_detail([unknown])[0]["msg"] == "String should match pattern '^x$'"
    for ctx in ({"pattern": ["^x$"]}, {"pattern": None}, "^x$", None):  # no str: no lookup
        assert validation_detail([{**err, "msg": "m", "ctx": ctx}])[0]["msg"] == "m"
    assert in_words(r"^[a-z_]{1,40}$", "1-40 characters: lower-case letters a-z or '_'")
    with pytest.raises(ValueError, match="already described"):
        in_words(r"^[a-z_]{1,40}$", "other words")
