"""Safe decoding of the JSON variants raw logs are written in: non-strict JSON and jsonpickle output.

Nothing here calls ``eval`` or imports ``jsonpickle``; a value this module does not recognise becomes a
:class:`JSONDecodeProblem` naming the file, which the readers turn into a frame problem (→ quarantine).

Non-strict JSON accepted (the variants Python/JS loggers produce, issue 5 §3):
``NaN``/``Infinity``/``-Infinity`` literals, ``//`` and ``/* */`` comments, trailing commas,
single-quoted strings and the Python literals ``True``/``False``/``None``.

jsonpickle values accepted (issue 5 §2): ``{"py/object": "numpy.ndarray", "dtype": d, "values": [...]}``
(nested lists, or base64 bytes with ``shape``/``byteorder``), numpy scalars
``{"py/object": "numpy.float64", "value": x}``, ``{"py/tuple": [...]}``, and CARLA ``RoadOption``
enums as ``{"py/reduce": [{"py/type": "...RoadOption"}, {"py/tuple": [v]}]}``. Any other ``py/…`` tag
is refused.
"""

from __future__ import annotations

import base64
import gzip
import json
from typing import Any

import numpy as np

__all__ = ["JSONDecodeProblem", "GZIP_MAGIC", "loads_lenient", "decode_jsonpickle", "load_json_bytes"]

GZIP_MAGIC = b"\x1f\x8b"
_NUMPY_DTYPES = frozenset({"bool", "bool_", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32",
                           "uint64", "float16", "float32", "float64", "int", "float"})
_ENUM_TYPES = ("RoadOption",)   # py/type suffixes whose py/reduce value is a plain int
_PYTHON_LITERALS = {"True": "true", "False": "false", "None": "null"}


class JSONDecodeProblem(ValueError):
    """A JSON document could not be decoded safely; the message names the source and the position."""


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
            while j < n and (text[j].isalnum() or text[j] == "_"):
                j += 1
            word = text[i:j]
            out.append(_PYTHON_LITERALS.get(word, word))
            i = j
        else:
            out.append(c)
            i += 1
    return "".join(out)


def loads_lenient(text: str, source: str = "<json>") -> tuple[Any, bool]:
    """Parse strict or non-strict JSON.

    Args:
        text: the document.
        source: file or member name used in error messages.

    Returns:
        ``(value, relaxed)``: the parsed value and whether the non-strict path was needed.

    Raises:
        JSONDecodeProblem: the text is not JSON in any accepted variant; the message names ``source``.
    """
    try:
        return json.loads(text), False
    except json.JSONDecodeError as strict_err:
        try:
            return json.loads(_relax(text)), True
        except (json.JSONDecodeError, JSONDecodeProblem) as e:
            raise JSONDecodeProblem(f"{source}: not valid JSON (strict: {strict_err.msg} at line "
                                    f"{strict_err.lineno} column {strict_err.colno}; non-strict: {e})") from e


def _decode_ndarray(obj: dict[str, Any], where: str) -> np.ndarray:
    dtype = str(obj.get("dtype", "float64"))
    if dtype not in _NUMPY_DTYPES:
        raise JSONDecodeProblem(f"{where}: numpy.ndarray with unsupported dtype {dtype!r}")
    values = obj.get("values")
    if isinstance(values, str):                              # jsonpickle binary mode: base64 + shape
        order = "<" if obj.get("byteorder", "<") in ("<", "|", "=") else ">"
        try:
            raw = base64.b64decode(values, validate=True)
            arr = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder(order))
            return arr.reshape(obj.get("shape", arr.shape)).astype(dtype)
        except ValueError as e:
            raise JSONDecodeProblem(f"{where}: numpy.ndarray base64 values do not decode: {e}") from e
    if not isinstance(values, list):
        raise JSONDecodeProblem(f"{where}: numpy.ndarray needs 'values' (list or base64), got {type(values).__name__}")
    try:
        return np.asarray(decode_jsonpickle(values, where), dtype=dtype)
    except (TypeError, ValueError) as e:
        raise JSONDecodeProblem(f"{where}: numpy.ndarray values do not fit dtype {dtype}: {e}") from e


def _decode_tagged(obj: dict[str, Any], where: str) -> Any:
    if "py/tuple" in obj:
        return [decode_jsonpickle(v, where) for v in obj["py/tuple"]]
    if "py/object" in obj:
        kind = str(obj["py/object"])
        if kind == "numpy.ndarray":
            return _decode_ndarray(obj, where)
        scalar = kind.removeprefix("numpy.")
        if kind.startswith("numpy.") and scalar in _NUMPY_DTYPES and "value" in obj:
            return np.asarray(obj["value"], dtype=scalar).item()
        raise JSONDecodeProblem(f"{where}: unsupported jsonpickle object {kind!r} (only numpy arrays and "
                                "scalars are decoded; nothing is executed)")
    if "py/reduce" in obj:
        red = obj["py/reduce"]
        if (isinstance(red, list) and len(red) >= 2 and isinstance(red[0], dict)
                and str(red[0].get("py/type", "")).endswith(_ENUM_TYPES)):
            args = decode_jsonpickle(red[1], where)
            if isinstance(args, list) and len(args) == 1 and isinstance(args[0], int):
                return args[0]
        raise JSONDecodeProblem(f"{where}: unsupported jsonpickle py/reduce (only RoadOption enums are decoded)")
    tag = next(k for k in obj if k.startswith("py/"))
    raise JSONDecodeProblem(f"{where}: unsupported jsonpickle tag {tag!r}")


def decode_jsonpickle(value: Any, where: str = "<json>") -> Any:
    """Replace jsonpickle-tagged values by plain Python/numpy values, recursively.

    Args:
        value: a parsed JSON value.
        where: source name for messages.

    Returns:
        The value with numpy arrays as ``np.ndarray``, numpy scalars as Python numbers, tuples as lists.

    Raises:
        JSONDecodeProblem: a ``py/`` tag this module does not decode (never executed).
    """
    if isinstance(value, dict):
        if any(k.startswith("py/") for k in value):
            return _decode_tagged(value, where)
        return {k: decode_jsonpickle(v, where) for k, v in value.items()}
    if isinstance(value, list):
        return [decode_jsonpickle(v, where) for v in value]
    return value


def load_json_bytes(data: bytes, source: str) -> tuple[Any, list[str]]:
    """Decode one JSON file or member: gzip (by magic bytes), UTF-8, non-strict JSON, jsonpickle.

    Args:
        data: the raw bytes.
        source: file or member name used in messages.

    Returns:
        ``(value, notes)``: the decoded value and notes on what was needed (``"gzip"``,
        ``"non-strict JSON"``), for the reader's metadata.

    Raises:
        JSONDecodeProblem: the bytes cannot be decoded; the message names ``source``.
    """
    notes: list[str] = []
    if data[:2] == GZIP_MAGIC:
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as e:
            raise JSONDecodeProblem(f"{source}: gzip stream is corrupt: {e}") from e
        notes.append("gzip")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise JSONDecodeProblem(f"{source}: not UTF-8 text: {e}") from e
    value, relaxed = loads_lenient(text, source)
    if relaxed:
        notes.append("non-strict JSON")
    return decode_jsonpickle(value, source), notes
