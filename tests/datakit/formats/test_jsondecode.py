"""Safe decoding of non-strict JSON and jsonpickle values (property tests against independent encoders)."""

from __future__ import annotations

import base64
import gzip
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from datakit.formats.jsondecode import JSONDecodeProblem, decode_jsonpickle, load_json_bytes, loads_lenient
from tests.datakit.formats.writers import encode_jsonpickle, nonstrict_dumps

_text = st.text(st.characters(codec="utf-8", exclude_categories=("Cs", "Cc")), max_size=8)
_scalar = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                    st.floats(allow_nan=False, allow_infinity=False, width=32), _text)
_json = st.recursive(_scalar, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                      st.dictionaries(_text, inner, max_size=4)), max_leaves=12)


@settings(max_examples=50, deadline=None)
@given(st.dictionaries(_text, _json, max_size=6))
def test_nonstrict_variant_decodes_to_same_value(obj: dict) -> None:
    value, _ = loads_lenient(nonstrict_dumps(obj))
    assert value == obj


@settings(max_examples=50, deadline=None)
@given(st.dictionaries(_text, _json, max_size=6))
def test_strict_json_takes_fast_path(obj: dict) -> None:
    value, relaxed = loads_lenient(json.dumps(obj))
    assert value == obj and relaxed is False


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(st.sampled_from([np.float64, np.float32, np.int64, np.uint8, np.int32]),
                  hnp.array_shapes(min_dims=1, max_dims=3, max_side=4),
                  elements={"allow_nan": False, "allow_infinity": False}))
def test_jsonpickle_ndarray_round_trip(arr: np.ndarray) -> None:
    doc = json.loads(json.dumps(encode_jsonpickle({"a": arr, "s": np.float64(1.5)})))
    out = decode_jsonpickle(doc)
    assert out["a"].dtype == arr.dtype and out["s"] == 1.5
    np.testing.assert_array_equal(out["a"], arr)


def test_jsonpickle_base64_values() -> None:
    arr = np.arange(6, dtype="<f4").reshape(2, 3)
    doc = {"py/object": "numpy.ndarray", "dtype": "float32", "shape": [2, 3], "byteorder": "<",
           "values": base64.b64encode(arr.tobytes()).decode()}
    np.testing.assert_array_equal(decode_jsonpickle(doc), arr)


def test_non_strict_literals() -> None:
    value, relaxed = loads_lenient("{'a': NaN, 'b': -Infinity, 'c': [1, 2,], # note\n 'd': None}")
    assert relaxed and math.isnan(value["a"]) and value["b"] == -math.inf
    assert value["c"] == [1, 2] and value["d"] is None


@pytest.mark.parametrize("doc, message", [
    ({"py/object": "os.system", "cmd": "rm -rf /"}, "unsupported jsonpickle object 'os.system'"),
    ({"py/reduce": [{"py/function": "builtins.eval"}, {"py/tuple": ["1"]}]}, "unsupported jsonpickle py/reduce"),
    ({"py/id": 3}, "unsupported jsonpickle tag 'py/id'"),
    ({"py/object": "numpy.ndarray", "dtype": "object", "values": [1]}, "unsupported dtype 'object'"),
])
def test_unknown_tags_refused(doc: dict, message: str) -> None:
    with pytest.raises(JSONDecodeProblem, match=message.replace("(", r"\(")):
        decode_jsonpickle({"x": doc}, "m.json")


def test_roadoption_enum_and_gzip_bytes() -> None:
    doc = {"cmd": {"py/reduce": [{"py/type": "agents.navigation.local_planner.RoadOption"}, {"py/tuple": [3]}]}}
    value, notes = load_json_bytes(gzip.compress(json.dumps(doc).encode()), "m.json.gz")
    assert value == {"cmd": 3} and notes == ["gzip"]
    with pytest.raises(JSONDecodeProblem, match=r"^m.json: not valid JSON"):
        load_json_bytes(b"{'a': ", "m.json")


# ---- what real loggers write, and what hostile input holds ---------------------

def test_python_reprs_of_lbc_str_dict_under_numpy_1_and_2() -> None:
    data = {"x": np.float64(-226.5), "speed": np.float64(-4.4e-08), "brake": False, "target_speed": 4,
            "theta": float("nan"), "steer": np.float64(-0.0), "big": float("inf")}
    plain = str({k: float(v) if isinstance(v, np.floating) else v for k, v in data.items()})   # numpy 1.x
    for text in (plain, str(data)):                                                             # numpy >= 2
        value, relaxed = loads_lenient(text)
        assert relaxed and value["x"] == -226.5 and value["speed"] == -4.4e-08 and value["brake"] is False
        assert value["target_speed"] == 4 and math.isnan(value["theta"]) and value["big"] == math.inf
    assert "np.float64(" in str(data)
    assert loads_lenient("{'f': np.True_, 'g': np.int64(3)}")[0] == {"f": True, "g": 3}


@pytest.mark.parametrize("doc, message", [
    ({"py/object": "numpy.float64", "value": "fast"}, "numpy.float64 value must be a number, got 'fast'"),
    ({"py/object": "numpy.int8", "value": 300}, "numpy.int8 value 300 does not fit"),
    ({"py/object": "numpy.float64", "value": [1, 2]}, "numpy.float64 value must be a number, got list"),
    ({"py/tuple": 5}, "py/tuple must hold a list, got 5"),
    ({"py/tuple": {"a": 1}}, "py/tuple must hold a list, got dict"),
    ({"py/object": "numpy.ndarray", "dtype": "float32", "values": "AAAA", "shape": [1.5]},
     "numpy.ndarray shape must be a list of integers >= 0, got list"),
    ({"py/object": "numpy.ndarray", "dtype": "int8", "values": [1, 1000]},
     "numpy.ndarray values do not fit dtype int8"),
    ({"py/object": "numpy.ndarray", "dtype": "float64", "values": "!!"}, "numpy.ndarray base64 values do not decode"),
    ({"py/object": 7}, "py/object must name a type, got 7"),
])
def test_malformed_known_tags_are_problems(doc: dict, message: str) -> None:
    with pytest.raises(JSONDecodeProblem, match="^m.json: " + message.replace("(", r"\(")):
        decode_jsonpickle({"x": doc}, "m.json")


_value = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6)
    | st.sampled_from(["numpy.ndarray", "numpy.float64", "numpy.int8", "float64", "int8", "AAAA", "py/tuple"]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["py/object", "py/tuple", "py/reduce", "py/type", "py/id", "dtype", "values", "value",
                         "shape", "byteorder", "x"]), inner, max_size=4), max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(_value)
def test_any_json_value_decodes_or_is_a_problem_never_another_error(value: object) -> None:
    try:
        decode_jsonpickle(value, "m.json")
    except JSONDecodeProblem as e:
        assert str(e).startswith("m.json: ")


@settings(max_examples=150, deadline=None)
@given(st.text(alphabet="{}[]',:\"0123456789.eE+-npTFNIaifulsrTrue#/*\n ()_", max_size=60))
def test_any_text_parses_or_is_a_problem(text: str) -> None:
    try:
        load_json_bytes(text.encode(), "m.json")
    except JSONDecodeProblem as e:
        assert str(e).startswith("m.json: ")
