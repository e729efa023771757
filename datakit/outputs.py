"""The rules every command that writes follows: never write where its input lies, never delete what it did not write.

A command checks its output against its inputs with :func:`check_apart` before touching anything,
and removes only files it can prove it wrote: files listed in its own index or journal, under its
own names (``docs/architecture.md`` § Outputs). Anything else found where it would write is
reported with :func:`refuse_foreign` and left alone.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Mapping

from datakit.errors import ConfigError, OutputNotWritableError

__all__ = ["check_apart", "refuse_foreign"]


def _resolved(p: Path) -> Path:
    return Path(p).expanduser().resolve(strict=False)


def check_apart(output: Path, inputs: Mapping[str, Path], option: str = "--out") -> None:
    """Refuse an output that is, contains, or lies inside any input (symbolic links followed).

    Args:
        output: the folder (or file) the command writes.
        inputs: what it reads, by how the user named it (``{"the raw input": raw}``).
        option: the option that chose the output, for the message.

    Raises:
        ConfigError: the output and an input overlap; the message says how and what to do.
    """
    out = _resolved(output)
    for what, path in inputs.items():
        src = _resolved(path)
        if out == src:
            how = f"{option} {output} is {what} itself"
        elif src in out.parents:
            how = f"{option} {output} lies inside {what} {path}: the input would then hold the output"
        elif out in src.parents:
            how = f"{what} {path} lies inside {option} {output}: writing there could replace the input"
        else:
            continue
        raise ConfigError(f"{how}; choose an {option} outside {what} (e.g. a sibling folder)")


def refuse_foreign(where: Path, foreign: Iterable[Path], action: str) -> None:
    """Raise if ``foreign`` (files datakit did not write, found where it would write) is not empty.

    Args:
        where: the output folder, for the message.
        foreign: the files found; nothing is done to them.
        action: what datakit was about to do, e.g. ``"replace the dataset"``.

    Raises:
        OutputNotWritableError: naming how many there are and the first few.
    """
    found = sorted(foreign)
    if found:
        names = ", ".join(str(p) for p in found[:3]) + (" …" if len(found) > 3 else "")
        raise OutputNotWritableError(f"{where}: refusing to {action}: it holds {len(found)} file(s) datakit did not "
                                     f"write ({names}); move them elsewhere or choose another output")
