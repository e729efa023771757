"""The compiled JSON-Schema checker: measurement and episode records against ``schemas/*.schema.json``.

The checker is compiled from the schema file itself into closures (no jsonschema call per frame): a
bare predicate (:func:`_compile_valid`, generated Python source) is the fast path every record
takes, and only a record it rejects goes through the explaining checker (:func:`_compile`), which
collects every problem as ``"<field> <what was expected>, got <what was found>"``. Numbers must also
be finite and within ±``MAX_ABS_NUMBER`` (1e20) everywhere, including in fields the schema leaves
open (JSON has no NaN, Python's json parser accepts it; a finite 1e308 would overflow statistics and
the EKF). Unknown schema keywords are an error, so the schema files and the checker cannot drift
apart.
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
    """True when every number anywhere inside ``v`` is finite and within ±MAX_ABS_NUMBER.

    For the fields the schema leaves open.
    """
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

    The node is translated into the source of one Python function (nested checks inlined, no call per
    field or array item: 27 → 9 µs per measurement record) and compiled. Only a record it
    rejects goes through the explaining checker of :func:`_compile`; the property tests hold the two
    (and jsonschema) to the same verdict.
    """
    gen = _ValidGen(root)
    gen.node(node, "v", 1)
    source = "def valid(v):\n" + "\n".join(gen.lines) + "\n    return True\n"
    namespace = dict(gen.consts, _all_finite=_all_finite)
    exec(compile(source, f"<schema predicate {root.get('$id', '')}>", "exec"), namespace)  # noqa: S102
    valid = namespace["valid"]
    valid.source = source  # type: ignore[attr-defined]  # for debugging: print(_compile_valid(...).source)
    return valid  # type: ignore[no-any-return]


class _ValidGen:
    """Emits the statements of :func:`_compile_valid`'s predicate: each check of a value held in a
    local variable ``return False``s on failure, so nested nodes compose by plain nesting."""

    def __init__(self, root: dict[str, Any]) -> None:
        self.root = root
        self.lines: list[str] = []
        self.consts: dict[str, Any] = {}
        self._n = 0

    def name(self, prefix: str, value: Any = None) -> str:
        self._n += 1
        name = f"_{prefix}{self._n}"
        if value is not None:
            self.consts[name] = value
        return name

    def emit(self, depth: int, line: str) -> None:
        self.lines.append("    " * depth + line)

    def number(self, x: str, lo: Any, hi: Any, xlo: Any) -> str:
        """The expression: ``x`` is an int or float, within ±MAX_ABS_NUMBER and the node's bounds (NaN fails)."""
        conds = [f"(type({x}) is float or type({x}) is int)", f"-{MAX_ABS_NUMBER!r} <= {x} <= {MAX_ABS_NUMBER!r}"]
        if lo is not None:
            conds.append(f"{x} >= {lo!r}")
        if hi is not None:
            conds.append(f"{x} <= {hi!r}")
        if xlo is not None:
            conds.append(f"{x} > {xlo!r}")
        return " and ".join(conds)

    def node(self, node: dict[str, Any], x: str, d: int) -> None:
        if "$ref" in node:
            node = {**self.root["$defs"][node["$ref"].removeprefix("#/$defs/")],
                    **{k: v for k, v in node.items() if k != "$ref"}}
        types = node.get("type")
        types = [types] if isinstance(types, str) else list(types or [])
        nullable = "null" in types
        types = [t for t in types if t != "null"]
        if nullable and not types:
            self.emit(d, f"if {x} is not None: return False")   # {"type": "null"}: nothing else passes
            return
        if nullable:
            self.emit(d, f"if {x} is not None:")
            d += 1
        lo, hi, xlo = node.get("minimum"), node.get("maximum"), node.get("exclusiveMinimum")
        number = self.number(x, lo, hi, xlo)
        if types == ["number"]:
            self.emit(d, f"if not ({number}): return False")
        elif types == ["integer"]:
            self.emit(d, f"if not ({number} and (type({x}) is int or {x}.is_integer())): return False")
        elif types and not (types == ["object"] and _OBJECT_KEYS & set(node)
                            or types == ["array"] and _ARRAY_KEYS & set(node)):   # else the container checks it
            pytypes = {"string": (str,), "boolean": (bool,), "object": (dict,), "array": (list,)}
            allowed = tuple(t for name in types for t in pytypes[name])
            assert len(allowed) == len(types), f"type combination not supported by the fast path: {types}"
            self.emit(d, f"if type({x}) not in {self.name('types', allowed)}: return False")
        if (lo, hi, xlo) != (None, None, None) and not ({"number", "integer"} & set(types)):
            self.emit(d, f"if type({x}) in (int, float) and not ({number}): return False")   # bounds: numbers only
        if "enum" in node:
            self.emit(d, f"if type({x}) is bool or {x} not in {self.name('enum', tuple(node['enum']))}: return False")
        if "const" in node:
            const = self.name("const", [node["const"]])
            self.emit(d, f"if not ({x} == {const}[0] and type({x}) is type({const}[0])): return False")
        if "pattern" in node:
            search = self.name("search", re.compile(node["pattern"]).search)
            self.emit(d, f"if type({x}) is str and {search}({x}) is None: return False")
        has_container = False
        if _OBJECT_KEYS & set(node):
            self.object(node, x, d, types == ["object"])
            has_container = True
        if _ARRAY_KEYS & set(node):
            self.array(node, x, d, types == ["array"])
            has_container = True
        if not has_container and (not types or "object" in types or "array" in types):
            self.emit(d, f"if not _all_finite({x}): return False")   # unconstrained: every number finite

    def object(self, node: dict[str, Any], x: str, d: int, only_objects: bool) -> None:
        if only_objects:
            self.emit(d, f"if type({x}) is not dict: return False")
        else:
            self.emit(d, f"if type({x}) is dict:")           # object keywords do not apply to other values
            d += 1
        if node.get("minProperties", 0):
            self.emit(d, f"if len({x}) < {node['minProperties']!r}: return False")
        for k in node.get("required", ()):
            self.emit(d, f"if {k!r} not in {x}: return False")
        alts = [tuple(alt["required"]) for alt in node.get("anyOf", ())]
        if alts:
            either = " or ".join("(" + " and ".join(f"{k!r} in {x}" for k in alt) + ")" for alt in alts) or "False"
            self.emit(d, f"if not ({either}): return False")
        props = node.get("properties", {})
        for k, sub in props.items():
            y = self.name("x")
            self.emit(d, f"{y} = {x}.get({k!r}, _missing)")
            self.emit(d, f"if {y} is not _missing:")
            self.node(sub, y, d + 1)
            self.emit(d + 1, "pass")
        self.consts["_missing"] = _MISSING
        extra = node.get("additionalProperties", True)
        known = self.name("known", frozenset(props))
        key, y = self.name("k"), self.name("x")
        self.emit(d, f"for {key}, {y} in {x}.items():")
        self.emit(d + 1, f"if {key} not in {known}:")
        if extra is True:
            self.emit(d + 2, f"if not _all_finite({y}): return False")
        elif extra is False:
            self.emit(d + 2, "return False")
        else:
            self.node(extra, y, d + 2)
            self.emit(d + 2, "pass")

    def array(self, node: dict[str, Any], x: str, d: int, only_arrays: bool) -> None:
        if only_arrays:
            self.emit(d, f"if type({x}) is not list: return False")
        else:
            self.emit(d, f"if type({x}) is list:")            # array keywords do not apply to other values
            d += 1
        n_min, n_max = node.get("minItems", 0), node.get("maxItems")
        if n_min:
            self.emit(d, f"if len({x}) < {n_min!r}: return False")
        if n_max is not None:
            self.emit(d, f"if len({x}) > {n_max!r}: return False")
        prefix = node.get("prefixItems", ())
        for i, sub in enumerate(prefix):
            y = self.name("x")
            self.emit(d, f"if len({x}) > {i}:")
            self.emit(d + 1, f"{y} = {x}[{i}]")
            self.node(sub, y, d + 1)
        if n_max is not None and n_max <= len(prefix):
            return                                            # no item beyond the prefix
        y = self.name("x")
        self.emit(d, f"for {y} in {x}[{len(prefix)}:]:" if prefix else f"for {y} in {x}:")
        if "items" in node:
            self.node(node["items"], y, d + 1)
            self.emit(d + 1, "pass")
        else:
            self.emit(d + 1, f"if not _all_finite({y}): return False")


_MISSING = object()
_OBJECT_KEYS = frozenset({"properties", "required", "additionalProperties", "minProperties", "anyOf"})
_ARRAY_KEYS = frozenset({"prefixItems", "items", "minItems", "maxItems"})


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
