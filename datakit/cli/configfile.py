"""``--config FILE``: a command's option defaults from a YAML or JSON file, through click's ``default_map``.

Precedence is defaults < file < flags, and it is click's own: the file's values become the command's
``default_map`` (an eager ``--config`` is read before any other parameter), so a flag on the command line
still wins and a value of the wrong type is refused like the flag's (exit 2, naming the option).

A file holds the command's options by name (``batch_size: 32`` or ``batch-size: 32``), flat or nested as the
stage's config is (``train: {batch_size: 32}``), so the ``config.json`` a run wrote — ``{"format":
"datakit-run", "stage": …, "config": {…}}`` — is itself a valid config, and so are ``drive.json`` and a
study's ``study.json``. Each command declares once how its config's keys map onto its options
(:func:`config_option`: the nested sections it lifts, the keys whose flag has another name). A key that
maps to no option must be a field of the config the command builds, holding what the options give
(:func:`build_config` compares them after building: e.g. ``model.encoder.latent_dim``, which no flag
sets); anything else is refused, naming every such key. Sections the stage resolves itself while it runs
(a policy's ``model`` and ``sources``) are records of an earlier run and are not read back.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Callable, Mapping, Sequence, TypeVar

import typer

from datakit.errors import ConfigError

__all__ = ["config_option", "read_config_file", "build_config", "MAX_CONFIG_BYTES"]

MAX_CONFIG_BYTES = 1 << 20      # a config file is options, not data
_MAX_DEPTH = 16                 # nesting levels of a config file
_REST = "datakit.config.rest"   # ctx.meta: (file, {dotted key: value}) of the keys no option took
C = TypeVar("C")


def read_config_file(path: Path, command: str = "") -> dict[str, Any]:
    """The mapping a ``--config`` file holds: YAML (``.yaml``/``.yml``) or JSON, bounded, no YAML aliases.

    A datakit record (a run's ``config.json``, ``drive.json``, ``study.json``) gives its ``config`` section;
    a run's config of another stage than ``command`` is refused.

    Raises:
        ConfigError: no such file, too large, not parseable, not a mapping, or nested too deep.
    """
    from datakit.safejson import read_json

    if not path.is_file():
        raise ConfigError(f"--config {path}: no such file; give a YAML or JSON file of the command's options")
    if path.stat().st_size > MAX_CONFIG_BYTES:
        raise ConfigError(f"--config {path}: {path.stat().st_size:,} bytes; a config file holds at most "
                          f"{MAX_CONFIG_BYTES:,}")
    if path.suffix.lower() in (".yaml", ".yml"):
        doc = _read_yaml(path)
    else:
        doc = read_json(path, "a JSON config file (--config)")
    if not isinstance(doc, dict):
        raise ConfigError(f"--config {path}: expected a mapping of option names to values, got "
                          f"{type(doc).__name__}")
    if isinstance(doc.get("format"), str) and doc["format"].startswith("datakit-") and isinstance(doc.get("config"),
                                                                                                 dict):
        if command and isinstance(doc.get("stage"), str) and doc["stage"] != command:
            raise ConfigError(f"--config {path}: the config of a {doc['stage']} run; give it to datakit "
                              f"{doc['stage']}, or write a config of datakit {command}'s options")
        doc = doc["config"]
    return doc


def _read_yaml(path: Path) -> Any:
    import yaml

    text = path.read_text(encoding="utf-8", errors="strict")
    try:
        if any(isinstance(e, yaml.AliasEvent) for e in yaml.parse(text, Loader=yaml.SafeLoader)):
            raise ConfigError(f"--config {path}: YAML aliases (*name) are not read; write each value out")
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"--config {path}: not valid YAML ({str(e).splitlines()[0]})") from e


def _leaves(doc: Mapping[str, Any], path: Path, prefix: str = "", depth: int = 0) -> dict[str, Any]:
    """``{"a.b": leaf}``: every non-mapping value by its dotted key (``-`` in names read as ``_``)."""
    if depth > _MAX_DEPTH:
        raise ConfigError(f"--config {path}: nested deeper than {_MAX_DEPTH} levels at {prefix or 'the top'}")
    out: dict[str, Any] = {}
    for key, value in doc.items():
        if not isinstance(key, str) or not key:
            raise ConfigError(f"--config {path}: option names are strings, got {key!r}")
        name = prefix + key.replace("-", "_")
        if isinstance(value, dict):
            out.update(_leaves(value, path, name + ".", depth + 1))
        else:
            out[name] = value
    return out


def _as_param(value: Any, param: Any) -> Any:
    """A file value as the option would be typed: a list for a comma-separated option joins with commas."""
    if isinstance(value, (list, tuple)) and not getattr(param, "multiple", False) and getattr(param, "nargs", 1) == 1:
        return ",".join(str(v) for v in value)
    return value


def config_option(lift: Sequence[str] = (), aliases: Mapping[str, str] | None = None) -> Any:
    """The ``--config FILE`` option of one command.

    Args:
        lift: nested sections whose keys are the command's options (``("train",)``: ``train.lr`` → ``--lr``).
        aliases: dotted key (after lifting) → parameter name, for keys whose flag is named otherwise
            (``{"route_length_m": "route_length", "model.latent_weight": "latent_weight"}``).

    Returns:
        The ``Annotated`` type of an eager option that fills the command's ``default_map`` and is not passed
        to the command function.
    """
    names = dict(aliases or {})

    def load(ctx: typer.Context, value: Path | None) -> None:
        if value is None:
            return
        try:
            leaves = _leaves(read_config_file(value, ctx.info_name or ""), value)
        except ConfigError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(code=1) from e
        params = {p.name: p for p in ctx.command.params if p.name}
        defaults: dict[str, Any] = {}
        rest: dict[str, Any] = {}
        for key, leaf in leaves.items():
            short = key
            while any(short.startswith(s + ".") for s in lift):
                short = short.split(".", 1)[1]
            name = names.get(short, short)
            if leaf is None or (leaf == "" and name in params and params[name].default is None):
                continue                               # unset: the option's own default
            if name in params and name != "config":
                defaults[name] = _as_param(leaf, params[name])
            else:
                rest[key] = leaf
        ctx.default_map = {**(ctx.default_map or {}), **defaults}
        ctx.meta[_REST] = (value, rest)

    return Annotated[Path | None, typer.Option(
        "--config", metavar="FILE", is_eager=True, expose_value=False, callback=load,
        help="YAML or JSON file of option defaults (a run's config.json is one); flags given here win.")]


def _flat(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {prefix.rstrip("."): value} if prefix else {}
        for k, v in value.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix.rstrip("."): value}


def build_config(ctx: typer.Context, make: Callable[[], C]) -> C:
    """``make()`` the command's config, then hold it against the ``--config`` keys no option took.

    Such a key must name a field of the config (``to_dict()``) and hold the value the options gave it; a
    section the config leaves empty (``None``, ``{}``) is the stage's to resolve while it runs, and a record
    of it from an earlier run is not read back.

    Raises:
        ConfigError: unknown keys (every one named), or keys whose value differs from what the options give.
    """
    cfg = make()
    path, rest = ctx.meta.get(_REST, (None, {}))
    if not rest:
        return cfg
    built = _flat(json.loads(json.dumps(cfg.to_dict(), default=str)))     # type: ignore[attr-defined]
    unknown, differ = [], []
    for key, value in sorted(rest.items()):
        parts = key.split(".")
        roots = [".".join(parts[:i]) for i in range(1, len(parts))]
        if any(r in built and built[r] in (None, {}) for r in roots):
            continue                                   # resolved by the stage (e.g. a policy's model, sources)
        if key not in built:
            unknown.append(key)
        elif json.loads(json.dumps(value, default=str)) != built[key]:
            differ.append(f"{key} {value!r} (the options give {built[key]!r})")
    if unknown:
        raise ConfigError(f"--config {path}: unknown option(s) {', '.join(unknown)}; see `datakit "
                          f"{ctx.info_name} --help`")
    if differ:
        raise ConfigError(f"--config {path}: no option sets {'; '.join(differ)}; remove the key or use the "
                          f"library's config to change it")
    return cfg
