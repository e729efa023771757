"""Safe decoding of the JSON variants raw logs are written in: non-strict JSON and jsonpickle output.

Nothing here calls ``eval`` or imports ``jsonpickle``; a value this module does not recognise becomes a
:class:`JSONDecodeProblem` naming the file, which the readers turn into a frame problem (→ quarantine).
Sizes, nesting and integer range are bounded by :mod:`datakit.safejson` (``Limits``).

Non-strict JSON accepted (the variants Python/JS loggers produce):
``NaN``/``Infinity``/``-Infinity`` literals, ``//`` and ``/* */`` comments, trailing commas,
single-quoted strings and the Python literals ``True``/``False``/``None``/``nan``/``inf`` — i.e.
``str(dict)`` as LBC's ``auto_pilot.py`` writes its measurements (``write_text(str(data))``), also
under numpy 2, whose scalars print as ``np.float64(0.75)``/``np.True_`` (unwrapped to their value).

jsonpickle values accepted: ``{"py/object": "numpy.ndarray", "dtype": d, "values": [...]}``
(nested lists, or base64 bytes with ``shape``/``byteorder``), numpy scalars
``{"py/object": "numpy.float64", "value": x}``, ``{"py/tuple": [...]}``, and CARLA ``RoadOption``
enums as ``{"py/reduce": [{"py/type": "...RoadOption"}, {"py/tuple": [v]}]}``. Any other ``py/…`` tag,
or a known tag with values of the wrong kind, is refused with a message naming the member.
"""

from __future__ import annotations

import base64
import json
from typing import Any

import numpy as np

from datakit.limits import DEFAULT_LIMITS, Limits
from datakit.safejson import GZIP_MAGIC, JSONDecodeProblem, inflate, parse_json

__all__ = ["JSONDecodeProblem", "GZIP_MAGIC", "loads_lenient", "decode_jsonpickle", "load_json_bytes"]

_NUMPY_DTYPES = frozenset({"bool", "bool_", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32",
                           "uint64", "float16", "float32", "float64", "int", "float"})
_ENUM_TYPES = ("RoadOption",)   # py/type suffixes whose py/reduce value is a plain int
# Python's reprs of the JSON literals (str(dict)), and of float('nan') / float('inf')
_PYTHON_LITERALS = {"True": "true", "False": "false", "None": "null", "nan": "NaN", "inf": "Infinity"}
# numpy 2 scalar reprs: np.float64(x) → x, np.True_ → true (LBC's str(dict) under numpy >= 2)
_NUMPY_REPR_SCALARS = frozenset({f"np.{t}" for t in _NUMPY_DTYPES | {"str_", "bytes_", "longdouble", "intp",
                                                                     "uintp", "double", "single", "half"}})
_NUMPY_REPR_CONSTANTS = {"np.True_": "true", "np.False_": "false", "np.nan": "NaN", "np.inf": "Infinity"}


def _relax(text: str) -> str:
    """Rewrite non-strict JSON into strict JSON (NaN/Infinity stay: ``json`` accepts them).

    One left-to-right scan that knows whether it is inside a string, so quotes, commas and slashes
    inside strings are never touched.
    """
    out: list[str] = []
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c in "\"'":                                      # a string: copy it, re-quoted with "
            j, chars = i + 1, []
            while j < n and text[j] != c:
                if text[j] == "\\" and j + 1 < n:
                    esc = text[j + 1]
                    chars.append("'" if esc == "'" else "\\" + esc)
                    j += 2
                    continue
                chars.append('\\"' if text[j] == '"' else text[j])
                j += 1
            if j >= n:
                raise JSONDecodeProblem(f"unterminated string starting at character {i}")
            out.append('"' + "".join(chars) + '"')
            i = j + 1
        elif text.startswith("//", i) or c == "#":          # line comment
            j = text.find("\n", i)
            i = n if j < 0 else j
        elif text.startswith("/*", i):                       # block comment
            j = text.find("*/", i + 2)
            if j < 0:
                raise JSONDecodeProblem(f"unterminated /* comment starting at character {i}")
            i = j + 2
        elif c in "}]":                                      # drop a trailing comma before } or ]
            while out and out[-1].isspace():
                out.pop()
            if out and out[-1] == ",":
                out.pop()
            out.append(c)
            i += 1
        elif c.isalpha():                                    # bare word: Python literal or JSON keyword
            j = i
            while j < n and (text[j].isalnum() or text[j] in "_."):
                j += 1
            word = text[i:j]
            if word in _NUMPY_REPR_CONSTANTS:
                out.append(_NUMPY_REPR_CONSTANTS[word])
            elif word in _NUMPY_REPR_SCALARS and j < n and text[j] == "(":   # np.float64(0.75) → 0.75
                k = text.find(")", j)
                if k < 0:
                    raise JSONDecodeProblem(f"unterminated {word}( starting at character {i}")
                out.append(_relax(text[j + 1:k]))
                j = k + 1
            else:
                out.append(_PYTHON_LITERALS.get(word, word))
            i = j
        else:
            out.append(c)
            i += 1
    return "".join(out)


def loads_lenient(text: str, source: str = "<json>", limits: Limits = DEFAULT_LIMITS) -> tuple[Any, bool]:
    """Parse strict or non-strict JSON within ``limits`` (size, nesting, integer range).

    Args:
        text: the document.
        source: file or member name used in error messages.
        limits: the bounds of :func:`datakit.safejson.parse_json`.

    Returns:
        ``(value, relaxed)``: the parsed value and whether the non-strict path was needed.

    Raises:
        JSONDecodeProblem: the text is not JSON in any accepted variant, or exceeds a limit; the
            message names ``source``.
    """
    try:
        return parse_json(text, source, limits, loads=_loads_strict), False
    except _StrictFailed as failed:
        strict_err = failed.error
    try:
        relaxed = _relax(text)
    except (JSONDecodeProblem, RecursionError) as e:
        relaxed, why = None, str(e) if isinstance(e, JSONDecodeProblem) else "nested too deep"
    if relaxed is not None:
        try:
            return parse_json(relaxed, source, limits), True
        except JSONDecodeProblem as e:
            if "not valid JSON" not in str(e):
                raise                   # a limit: say so, not "not valid JSON"
            why = str(e).split(": not valid JSON ", 1)[-1].strip("()")
    raise JSONDecodeProblem(f"{source}: not valid JSON (strict: {strict_err.msg} at line {strict_err.lineno} "
                            f"column {strict_err.colno}; non-strict: {why})")


class _StrictFailed(Exception):
    """The strict parser refused the text (the non-strict one gets a try)."""

    def __init__(self, error: json.JSONDecodeError) -> None:
        super().__init__(str(error))
        self.error = error


def _loads_strict(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise _StrictFailed(e) from None


_NUMPY_ERRORS = (TypeError, ValueError, OverflowError, AttributeError, MemoryError)


def _decode_ndarray(obj: dict[str, Any], where: str) -> np.ndarray:
    dtype = obj.get("dtype", "float64")
    if not isinstance(dtype, str) or dtype not in _NUMPY_DTYPES:
        raise JSONDecodeProblem(f"{where}: numpy.ndarray with unsupported dtype {_short(dtype)}")
    values = obj.get("values")
    if isinstance(values, str):                              # jsonpickle binary mode: base64 + shape
        order = "<" if obj.get("byteorder", "<") in ("<", "|", "=") else ">"
        shape = obj.get("shape")
        if shape is not None and not (isinstance(shape, list) and all(type(n) is int and n >= 0 for n in shape)):
            raise JSONDecodeProblem(f"{where}: numpy.ndarray shape must be a list of integers >= 0, "
                                    f"got {_short(shape)}")
        try:
            raw = base64.b64decode(values, validate=True)
            arr = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder(order))
            return arr.reshape(arr.shape if shape is None else shape).astype(dtype)
        except _NUMPY_ERRORS as e:
            raise JSONDecodeProblem(f"{where}: numpy.ndarray base64 values do not decode: {e}") from e
    if not isinstance(values, list):
        raise JSONDecodeProblem(f"{where}: numpy.ndarray needs 'values' (list or base64), got {type(values).__name__}")
    try:
        return np.asarray(decode_jsonpickle(values, where), dtype=dtype)
    except _NUMPY_ERRORS as e:
        raise JSONDecodeProblem(f"{where}: numpy.ndarray values do not fit dtype {dtype}: {e}") from e


def _decode_scalar(obj: dict[str, Any], scalar: str, where: str) -> Any:
    value = obj["value"]
    if type(value) not in (int, float, bool):
        raise JSONDecodeProblem(f"{where}: numpy.{scalar} value must be a number, got {_short(value)}")
    try:
        return np.asarray(value, dtype=scalar).item()
    except _NUMPY_ERRORS as e:                               # e.g. 300 for int8: out of bounds
        raise JSONDecodeProblem(f"{where}: numpy.{scalar} value {_short(value)} does not fit: {e}") from e


def _short(value: Any) -> str:
    text = repr(value) if not isinstance(value, (dict, list)) else type(value).__name__
    return text if len(text) <= 40 else text[:37] + "..."


def _decode_tagged(obj: dict[str, Any], where: str) -> Any:
    if "py/tuple" in obj:
        items = obj["py/tuple"]
        if not isinstance(items, list):
            raise JSONDecodeProblem(f"{where}: py/tuple must hold a list, got {_short(items)}")
        return [decode_jsonpickle(v, where) for v in items]
    if "py/object" in obj:
        kind = obj["py/object"]
        if not isinstance(kind, str):
            raise JSONDecodeProblem(f"{where}: py/object must name a type, got {_short(kind)}")
        if kind == "numpy.ndarray":
            return _decode_ndarray(obj, where)
        scalar = kind.removeprefix("numpy.")
        if kind.startswith("numpy.") and scalar in _NUMPY_DTYPES and "value" in obj:
            return _decode_scalar(obj, scalar, where)
        raise JSONDecodeProblem(f"{where}: unsupported jsonpickle object {_short(kind)} (only numpy arrays and "
                                "scalars are decoded; nothing is executed)")
    if "py/reduce" in obj:
        red = obj["py/reduce"]
        if (isinstance(red, list) and len(red) >= 2 and isinstance(red[0], dict)
                and str(red[0].get("py/type", "")).endswith(_ENUM_TYPES)):
            args = decode_jsonpickle(red[1], where)
            if isinstance(args, list) and len(args) == 1 and type(args[0]) is int:
                return args[0]
        raise JSONDecodeProblem(f"{where}: unsupported jsonpickle py/reduce (only RoadOption enums are decoded)")
    tag = next(k for k in obj if k.startswith("py/"))
    raise JSONDecodeProblem(f"{where}: unsupported jsonpickle tag {_short(tag)}")


def decode_jsonpickle(value: Any, where: str = "<json>") -> Any:
    """Replace jsonpickle-tagged values by plain Python/numpy values, recursively.

    Args:
        value: a parsed JSON value (nested at most ``Limits.max_json_depth`` levels: parse it with
            :func:`loads_lenient` or :func:`datakit.safejson.parse_json` first).
        where: source name for messages.

    Returns:
        The value with numpy arrays as ``np.ndarray``, numpy scalars as Python numbers, tuples as lists.

    Raises:
        JSONDecodeProblem: a ``py/`` tag this module does not decode (never executed), or a known
            tag whose values are of the wrong kind; nothing else.
    """
    if isinstance(value, dict):
        if any(isinstance(k, str) and k.startswith("py/") for k in value):
            return _decode_tagged(value, where)
        return {k: decode_jsonpickle(v, where) for k, v in value.items()}
    if isinstance(value, list):
        return [decode_jsonpickle(v, where) for v in value]
    return value


def load_json_bytes(data: bytes, source: str, limits: Limits = DEFAULT_LIMITS) -> tuple[Any, list[str]]:
    """Decode one JSON file or member: gzip (by magic bytes), UTF-8, non-strict JSON, jsonpickle.

    Args:
        data: the raw bytes.
        source: file or member name used in messages.
        limits: size and nesting bounds (a gzip member is inflated up to ``max_json_bytes``).

    Returns:
        ``(value, notes)``: the decoded value and notes on what was needed (``"gzip"``,
        ``"non-strict JSON"``), for the reader's metadata.

    Raises:
        JSONDecodeProblem: the bytes cannot be decoded or exceed a limit; the message names ``source``.
    """
    notes: list[str] = []
    if data[:2] == GZIP_MAGIC:
        data = inflate(data, limits.max_json_bytes, source)
        notes.append("gzip")
    if len(data) > limits.max_json_bytes:
        raise JSONDecodeProblem(f"{source}: larger than max_json_bytes ({limits.max_json_bytes:,} bytes); not read")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise JSONDecodeProblem(f"{source}: not UTF-8 text ({e})") from e
    value, relaxed = loads_lenient(text, source, limits)
    if relaxed:
        notes.append("non-strict JSON")
    return decode_jsonpickle(value, source), notes
