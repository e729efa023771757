"""Tests of datakit/schemacheck.py: the compiled checker on small generated schemas, against jsonschema.

The record-level property tests (records generated from ``schemas/measurement.schema.json``, every
single mutation reported with its field and file) live in ``test_validation.py``, which runs the
checker through the frame validator; here the compiler itself is held to jsonschema's verdict on
every keyword it supports, including combinations the shipped schemas do not use yet.
"""

from __future__ import annotations

import math
from typing import Any

import jsonschema
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from datakit.ingest.schemacheck import _compile, _compile_valid, check_measurement, format_value, is_json_type

PROPS = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ---- strategies ----------------------------------------------------------------------------------

_scalars = (st.none() | st.booleans() | st.integers(-5, 5) | st.floats(-5, 5, allow_nan=False)
            | st.sampled_from(["", "a", "ab", "b1", "x-y"]))
json_values = st.recursive(_scalars, lambda inner: st.lists(inner, max_size=3)
                           | st.dictionaries(st.sampled_from("abc"), inner, max_size=3), max_leaves=6)


@st.composite
def _number_node(draw: Any, name: str) -> dict[str, Any]:
    node: dict[str, Any] = {"type": name}
    lo = draw(st.none() | st.integers(-3, 1))
    hi = draw(st.none() | st.integers(2, 4))
    if lo is not None:
        node["exclusiveMinimum" if draw(st.booleans()) else "minimum"] = lo
    if hi is not None:
        node["maximum"] = hi
    return node


def _leaf_nodes() -> st.SearchStrategy[dict[str, Any]]:
    return st.one_of(
        _number_node("number"), _number_node("integer"),
        st.just({"type": "string"}), st.just({"type": "string", "pattern": "^[a-z]+$"}),
        st.just({"type": "boolean"}), st.just({"type": "null"}),
        st.sampled_from(["number", "string", "integer", "boolean"]).map(lambda t: {"type": [t, "null"]}),
        st.just({"enum": [1, 2, "a"]}), st.just({"const": "a"}), st.just({}),
    )


def _container_nodes(inner: st.SearchStrategy[dict[str, Any]]) -> st.SearchStrategy[dict[str, Any]]:
    keys = st.sampled_from("abc")
    obj = st.fixed_dictionaries(
        {"type": st.just("object"), "properties": st.dictionaries(keys, inner, max_size=2)},
        optional={"required": st.lists(keys, max_size=2, unique=True),
                  "additionalProperties": st.booleans() | inner, "minProperties": st.integers(1, 2),
                  "anyOf": st.just([{"required": ["a"]}, {"required": ["b"]}])})
    arr = st.fixed_dictionaries(
        {"type": st.just("array")},
        optional={"items": inner, "prefixItems": st.lists(inner, min_size=1, max_size=2),
                  "minItems": st.integers(0, 2), "maxItems": st.integers(2, 3)})
    return obj | arr


schemas = st.recursive(_leaf_nodes(), _container_nodes, max_leaves=4)


def _verdicts(schema: dict[str, Any], value: Any) -> tuple[bool, list[tuple[str, str]]]:
    problems: list[tuple[str, str]] = []
    _compile(schema, schema)(value, "", problems)
    return _compile_valid(schema, schema)(value), problems


# ---- properties ----------------------------------------------------------------------------------

@PROPS
@given(schemas, json_values)
def test_fast_path_explainer_and_jsonschema_agree(schema: dict[str, Any], value: Any) -> None:
    fast, problems = _verdicts(schema, value)
    assert fast == (not problems), (schema, value, problems)
    assert jsonschema.Draft202012Validator(schema).is_valid(value) == fast, (schema, value, problems)


@PROPS
@given(schemas, st.sampled_from([math.nan, math.inf, -math.inf]))
def test_non_finite_numbers_are_rejected_wherever_they_are(schema: dict[str, Any], bad: float) -> None:
    for value in (bad, [bad], {"a": bad}, {"a": [1, {"b": bad}]}):
        fast, problems = _verdicts(schema, value)
        assert not fast and problems, (schema, value)  # wrong type, or "must be finite": never accepted


# ---- by example ----------------------------------------------------------------------------------

@pytest.mark.parametrize(("schema", "value", "expected"), [
    ({"type": "null"}, 5, [("", "must be a null, got integer 5")]),
    ({"type": "number", "minimum": 0, "exclusiveMinimum": 0}, 0, [("", "must be >= 0 and > 0, got 0")]),
    ({"type": "number", "exclusiveMinimum": 0, "maximum": 180}, 181, [("", "must be > 0 and <= 180, got 181")]),
    ({"type": "object", "properties": {"a": {"type": "integer"}}, "additionalProperties": False},
     {"a": 1.5, "z": 1}, [("a", "must be an integer, got number 1.5"), ("z", "is not a known field")]),
    ({"type": "array", "prefixItems": [{"type": "string"}], "minItems": 2}, [3],
     [("", "must have at least 2 items, got 1"), ("[0]", "must be a string, got integer 3")]),
])
def test_explaining_messages(schema: dict[str, Any], value: Any, expected: list[tuple[str, str]]) -> None:
    fast, problems = _verdicts(schema, value)
    assert problems == expected and not fast


def test_unsupported_keyword_is_refused_at_compile_time() -> None:
    with pytest.raises(AssertionError, match=r"schema keywords not supported by the checker: \['oneOf'\]"):
        _compile({"oneOf": [{"type": "string"}]}, {})


def test_format_value_and_is_json_type() -> None:
    assert [format_value(v) for v in (math.nan, math.inf, -math.inf, 1.5, {}, [], "x" * 50)] == [
        "NaN", "inf", "-inf", "1.5", "object", "array", repr("x" * 50)[:37] + "..."]
    assert is_json_type(3.0, "integer") and not is_json_type(3.5, "integer")
    assert is_json_type(None, "null") and not is_json_type(True, "number") and is_json_type(True, "boolean")


def test_check_measurement_reports_a_non_object() -> None:
    assert check_measurement("frame") == ["record must be an object, got string 'frame'"]
