"""The compiled JSON-Schema checker: measurement and episode records against ``schemas/*.schema.json``.

The checker is compiled from the schema file itself into closures (no jsonschema call per frame): a
bare predicate (:func:`_compile_valid`) is the fast path every record takes, and only a record it
rejects goes through the explaining checker (:func:`_compile`), which collects every problem as
``"<field> <what was expected>, got <what was found>"``. Numbers must also be finite and within
±``MAX_ABS_NUMBER`` (1e20) everywhere, including in fields the schema leaves open (JSON has no NaN,
Python's json parser accepts it; a finite 1e308 would overflow statistics and the EKF).
Unknown schema keywords are an error, so the schema files and the checker cannot drift apart.
"""

from __future__ import annotations

import math
import re
from typing import Any, Callable

from datakit.limits import MAX_ABS_NUMBER
from datakit.schema import load_json_schema

__all__ = ["check_measurement", "check_episode_meta", "format_value", "is_json_type"]

# problems of a checked value are (field path, what) pairs; the caller prefixes the file
Check = Callable[[Any, str, list], None]
_ANNOTATIONS = {"$schema", "$id", "title", "description", "$comment", "default", "examples", "$defs"}
_JSON_TYPE = {dict: "object", list: "array", str: "string", bool: "boolean", int: "integer",
              float: "number", type(None): "null"}


def format_value(value: Any) -> str:
    """A value as a problem message shows it: NaN/inf spelled out, containers by kind, long text cut."""
    if isinstance(value, float):
        if math.isnan(value):
            return "NaN"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, (dict, list)):
        return _JSON_TYPE[type(value)]
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _got(value: Any) -> str:
    if type(value) is float and not math.isfinite(value):
        return format_value(value)  # "got NaN" says it all
    kind = _JSON_TYPE.get(type(value), type(value).__name__)
    return kind if isinstance(value, (dict, list)) else f"{kind} {format_value(value)}"


def is_json_type(value: Any, name: str) -> bool:
    """True when ``value`` is of JSON-Schema type ``name`` (an integral float counts as an integer)."""
    t = type(value)
    if name == "number":
        return t is float or t is int
    if name == "integer":
        return t is int or (t is float and value.is_integer())
    return _JSON_TYPE.get(t) == name or (name == "null" and value is None)


def _field(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


_BOUND = f"within ±{MAX_ABS_NUMBER:g}"


def _in_bound(v: Any) -> bool:
    """A number (int or float) is finite and of magnitude at most MAX_ABS_NUMBER (NaN fails too)."""
    return -MAX_ABS_NUMBER <= v <= MAX_ABS_NUMBER


def _number_problem(v: Any) -> str | None:
    if type(v) is float and not math.isfinite(v):
        return f"must be finite, got {format_value(v)}"
    if not _in_bound(v):
        return f"must be {_BOUND}, got {format_value(v)}"
    return None


def _all_finite(v: Any) -> bool:
    """True when every number anywhere inside ``v`` is finite and within ±MAX_ABS_NUMBER (fields the schema leaves open)."""
    t = type(v)
    if t is float or t is int:
        return _in_bound(v)
    if t is list:
        return all(_all_finite(x) for x in v)
    if t is dict:
        return all(_all_finite(x) for x in v.values())
    return True


def _explain_finite(v: Any, path: str, out: list) -> None:
    t = type(v)
    if (t is float or t is int) and not _in_bound(v):
        out.append((path, _number_problem(v)))
    elif t is list:
        for i, x in enumerate(v):
            _explain_finite(x, f"{path}[{i}]", out)
    elif t is dict:
        for k, x in v.items():
            _explain_finite(x, _field(path, k), out)


def _compile(node: dict[str, Any], root: dict[str, Any]) -> Check:
    """Turn one schema node into a closure; unknown keywords are an error, so schema and checker agree."""
    node = dict(node)
    if "$ref" in node:
        ref = node.pop("$ref")
        assert ref.startswith("#/$defs/"), f"unsupported $ref {ref}"
        node = {**root["$defs"][ref.removeprefix("#/$defs/")], **node}
    unknown = set(node) - _ANNOTATIONS - {
        "type", "properties", "required", "additionalProperties", "minProperties", "items",
        "prefixItems", "minItems", "maxItems", "minimum", "maximum", "exclusiveMinimum", "enum",
        "const", "pattern", "anyOf"}
    assert not unknown, f"schema keywords not supported by the checker: {sorted(unknown)}"
    checks: list[Check] = []                  # value checks (enum, const, pattern)
    by_kind: dict[type, Check] = {}           # container checks, run when the value is a dict / list

    types = node.get("type")
    types = [types] if isinstance(types, str) else types
    if types:
        allowed = " or ".join("a number" if t == "number" else f"an {t}" if t[0] in "aeio" else f"a {t}"
                              for t in types)

        def check_type(v: Any, path: str, out: list, types: list = types, allowed: str = allowed) -> bool:
            for t in types:
                if is_json_type(v, t):
                    return True
            out.append((path, f"must be {allowed}, got {_got(v)}"))
            return False
    else:
        check_type = None  # type: ignore[assignment]

    lo, hi, xlo = node.get("minimum"), node.get("maximum"), node.get("exclusiveMinimum")
    if lo is not None and hi is not None and xlo is None:
        bound = f"in [{lo}, {hi}]"
    else:
        bound = " and ".join(f"{op} {b}" for op, b in ((">=", lo), (">", xlo), ("<=", hi)) if b is not None)
    ok_range = None if not bound else (
        lambda v: (lo is None or v >= lo) and (xlo is None or v > xlo) and (hi is None or v <= hi))

    def check_number(v: Any, path: str, out: list) -> None:
        # every number must be finite and bounded (JSON has no NaN, Python's json parser accepts it)
        if not _in_bound(v):
            out.append((path, _number_problem(v)))
        elif ok_range is not None and not ok_range(v):
            out.append((path, f"must be {bound}, got {format_value(v)}"))

    if "enum" in node:
        options = node["enum"]
        listed = ", ".join(format_value(o) for o in options)

        def check_enum(v: Any, path: str, out: list) -> None:
            if type(v) is float and not math.isfinite(v):
                return  # check_number said so
            if not any(v == o and type(v) is not bool for o in options):
                out.append((path, f"must be one of {listed}, got {format_value(v)}"))
        checks.append(check_enum)
    if "const" in node:
        const = node["const"]

        def check_const(v: Any, path: str, out: list) -> None:
            if v != const or type(v) is not type(const):
                out.append((path, f"must be {format_value(const)}, got {_got(v)}"))
        checks.append(check_const)
    if "pattern" in node:
        regex = re.compile(node["pattern"])

        def check_pattern(v: Any, path: str, out: list) -> None:
            if type(v) is str and not regex.search(v):
                out.append((path, f"must match {regex.pattern}, got {format_value(v)}"))
        checks.append(check_pattern)

    props = {k: _compile(v, root) for k, v in node.get("properties", {}).items()}
    required = tuple(node.get("required", ()))
    extra = node.get("additionalProperties", True)
    extra_check = _compile(extra, root) if isinstance(extra, dict) else None
    min_props = node.get("minProperties")
    any_required = [tuple(alt["required"]) for alt in node.get("anyOf", ())]
    assert all(set(alt) == {"required"} for alt in node.get("anyOf", ())), "anyOf supports only required"
    if props or required or extra is not True or min_props or any_required:
        def check_object(v: dict, path: str, out: list) -> None:
            for key in required:
                if key not in v:
                    out.append((_field(path, key), "is required but missing"))
            if any_required and not any(all(k in v for k in alt) for alt in any_required):
                out.append((path, f"needs {' or '.join('+'.join(alt) for alt in any_required)}, found none of them"))
            if min_props and len(v) < min_props:
                entries = "entry" if min_props == 1 else "entries"
                out.append((path, f"must have at least {min_props} {entries}, got {len(v)}"))
            for key, value in v.items():
                sub = props.get(key)
                if sub is not None:
                    sub(value, _field(path, key), out)
                elif extra is False:
                    out.append((_field(path, key), "is not a known field"))
                elif extra_check is not None:
                    extra_check(value, _field(path, key), out)
                else:
                    _explain_finite(value, _field(path, key), out)
        by_kind[dict] = check_object

    prefix = [_compile(p, root) for p in node.get("prefixItems", ())]
    items = _compile(node["items"], root) if "items" in node else None
    n_min, n_max = node.get("minItems"), node.get("maxItems")
    if prefix or items or n_min is not None or n_max is not None:
        count = (f"exactly {n_min}" if n_min == n_max else
                 f"at least {n_min}" if n_max is None else f"{n_min} to {n_max}")

        def check_array(v: list, path: str, out: list) -> None:
            n = len(v)
            if (n_min is not None and n < n_min) or (n_max is not None and n > n_max):
                out.append((path, f"must have {count} items, got {n}"))
            for i, value in enumerate(v):
                sub = prefix[i] if i < len(prefix) else items
                if sub is not None:
                    sub(value, f"{path}[{i}]", out)
                else:
                    _explain_finite(value, f"{path}[{i}]", out)
        by_kind[list] = check_array

    def check(v: Any, path: str, out: list) -> None:
        if check_type is not None and not check_type(v, path, out):
            return
        t = type(v)
        if t is float or t is int:
            check_number(v, path, out)
        for c in checks:
            c(v, path, out)
        container = by_kind.get(t)
        if container is not None:
            container(v, path, out)
        elif t is list or t is dict:
            _explain_finite(v, path, out)  # no constraint on its items, but every number must be finite
    return check


def _compile_valid(node: dict[str, Any], root: dict[str, Any]) -> Callable[[Any], bool]:
    """The same schema node as a bare predicate: the fast path taken for every frame.

    Only a record it rejects goes through the explaining checker of :func:`_compile`; the
    property tests hold the two to the same verdict.
    """
    if "$ref" in node:
        node = {**root["$defs"][node["$ref"].removeprefix("#/$defs/")],
                **{k: v for k, v in node.items() if k != "$ref"}}
    preds: list[Callable[[Any], bool]] = []
    types = node.get("type")
    types = [types] if isinstance(types, str) else (types or [])
    nullable = "null" in types
    types = [t for t in types if t != "null"]
    lo, hi, xlo = node.get("minimum"), node.get("maximum"), node.get("exclusiveMinimum")
    lo = -math.inf if lo is None else lo
    hi = math.inf if hi is None else hi
    xlo = -math.inf if xlo is None else xlo

    bound = MAX_ABS_NUMBER

    def number(v: Any) -> bool:
        t = type(v)
        if t is float or t is int:
            return -bound <= v <= bound and lo <= v <= hi and v > xlo   # NaN fails every comparison
        return False

    if types == ["number"]:
        preds.append(number)
    elif types == ["integer"]:
        preds.append(lambda v: number(v) and (type(v) is int or v.is_integer()))
    elif types:
        pytypes = {"string": (str,), "boolean": (bool,), "object": (dict,), "array": (list,)}
        allowed = tuple(t for name in types for t in pytypes[name])
        assert len(allowed) == len(types), f"type combination not supported by the fast path: {types}"
        preds.append(lambda v: type(v) in allowed)
    has_bounds = any(k in node for k in ("minimum", "maximum", "exclusiveMinimum"))
    if has_bounds and not ({"number", "integer"} & set(types)):
        preds.append(lambda v: type(v) not in (int, float) or number(v))  # bounds apply to numbers only
    if "enum" in node:
        options = tuple(node["enum"])
        preds.append(lambda v: type(v) is not bool and v in options)  # NaN is in no tuple
    if "const" in node:
        const = node["const"]
        preds.append(lambda v: v == const and type(v) is type(const))
    if "pattern" in node:
        search = re.compile(node["pattern"]).search
        preds.append(lambda v: type(v) is not str or search(v) is not None)
    has_container = False  # an object or array predicate checks the items
    if "properties" in node or "required" in node or "additionalProperties" in node \
            or "minProperties" in node or "anyOf" in node:
        props = tuple((k, _compile_valid(v, root)) for k, v in node.get("properties", {}).items())
        known = {k for k, _ in props}
        required = tuple(node.get("required", ()))
        extra = node.get("additionalProperties", True)
        extra_pred = _compile_valid(extra, root) if isinstance(extra, dict) else None
        min_props = node.get("minProperties", 0)
        alts = tuple(tuple(alt["required"]) for alt in node.get("anyOf", ()))
        missing = object()

        only_objects = types == ["object"]  # then this predicate is also the type check (see below)

        def obj(v: Any) -> bool:
            if type(v) is not dict:
                return not only_objects  # object keywords do not apply to other values
            if len(v) < min_props:
                return False
            for k in required:
                if k not in v:
                    return False
            if alts and not any(all(k in v for k in alt) for alt in alts):
                return False
            for k, pred in props:
                x = v.get(k, missing)
                if x is not missing and not pred(x):
                    return False
            for k, x in v.items():
                if k not in known:
                    if extra is True:
                        if not _all_finite(x):
                            return False
                    elif extra is False or not extra_pred(x):  # type: ignore[misc]
                        return False
            return True
        preds.append(obj)
        has_container = True
    if "prefixItems" in node or "items" in node or "minItems" in node or "maxItems" in node:
        prefix = tuple(_compile_valid(p, root) for p in node.get("prefixItems", ()))
        items = _compile_valid(node["items"], root) if "items" in node else None
        n_min, n_max = node.get("minItems", 0), node.get("maxItems", math.inf)

        only_arrays = types == ["array"]

        def arr(v: Any) -> bool:
            if type(v) is not list:
                return not only_arrays  # array keywords do not apply to other values
            if not n_min <= len(v) <= n_max:
                return False
            for pred, x in zip(prefix, v):
                if not pred(x):
                    return False
            rest = items or _all_finite
            for x in v[len(prefix):]:
                if not rest(x):
                    return False
            return True
        preds.append(arr)
        has_container = True

    if not has_container and (not types or "object" in types or "array" in types):
        preds.append(_all_finite)  # unconstrained items: still every number anywhere must be finite
    elif len(preds) > 1 and types in (["object"], ["array"]):
        preds = preds[1:]  # the object/array predicate checks the container type itself
    if nullable and not types:
        return lambda v: v is None  # {"type": "null"}: nothing else passes
    if not preds:
        return _all_finite  # no constraint but still: every number anywhere must be finite
    if len(preds) == 1:
        (only,) = preds
    elif len(preds) == 2:
        first, second = preds
        only = lambda v: first(v) and second(v)  # noqa: E731
    else:
        chain = tuple(preds)
        only = lambda v: all(p(v) for p in chain)  # noqa: E731
    return (lambda v: v is None or only(v)) if nullable else only


_CHECKERS: dict[str, tuple[Callable[[Any], bool], Check]] = {}


def _checker(name: str) -> tuple[Callable[[Any], bool], Check]:
    if name not in _CHECKERS:
        schema = load_json_schema(name)
        _CHECKERS[name] = (_compile_valid(schema, schema), _compile(schema, schema))
    return _CHECKERS[name]


def _run(name: str, record: Any) -> list[str]:
    if type(record) is not dict:
        return [f"record must be an object, got {_got(record)}"]
    valid, explain = _checker(name)
    if valid(record):
        return []
    out: list[tuple[str, str]] = []
    explain(record, "", out)
    return [f"{path} {what}" if path else what for path, what in out]


def check_measurement(record: Any) -> list[str]:
    """Check a measurement record against ``schemas/measurement.schema.json``.

    Args:
        record: the parsed measurement (any JSON value).

    Returns:
        Every problem, each naming its field, e.g. ``"control.steer must be in [-1, 1], got 1.5"``
        (no file prefix); empty when the record is valid. Numbers must also be finite.
    """
    return _run("measurement", record)


def check_episode_meta(meta: Any) -> list[str]:
    """Check episode metadata against ``schemas/episode.schema.json`` (same message style)."""
    return _run("episode", meta)
