"""What a config option may hold: the one check every stage config's ``__post_init__`` makes.

A config declares each option's kind and bound once, as a table, and :func:`check_options` refuses the
first value outside it with one line that names the option and says the bound::

    check_options(self, batch_size=Int(1, 65_536), lr=Real(0, 10, low_open=True),
                  optimizer=Choice(OPTIMIZERS), resume=Flag())
    # ConfigError: --batch-size: expected an integer in 1..65536, got 1000000000

Every option has an upper bound too, so no value can ask for more memory, time or processes than a
machine has (``-b 1000000000``), overflow a generator (``--seed 2**70``) or carry a float that is not a
usable number (``--lr 1e300``). ``bool`` is never an integer here (``True`` is not a batch size), and a
flag is ``True`` or ``False``, never ``"yes"``. The option is named as its command-line flag
(``batch_size`` → ``--batch-size``) unless the spec gives another name (``Int(..., option="--route-length")``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

from datakit.errors import ConfigError

__all__ = ["Int", "Real", "Choice", "Flag", "Names", "check_options", "option_name", "SEED", "WORKERS",
           "PROCESSES", "THREADS", "BATCH", "PIXELS", "MAX_SEED"]

MAX_SEED = 2**32 - 1          # numpy's legacy seeding takes at most 32 bits; every generator here is seeded with it


def option_name(field: str) -> str:
    """The command-line flag of a config field: ``batch_size`` → ``--batch-size``."""
    return "--" + field.replace("_", "-")


@dataclass(frozen=True)
class Int:
    """An integer in ``low..high`` (both included); ``none=True`` also lets ``None`` through."""

    low: int
    high: int
    none: bool = False
    option: str = ""

    def problem(self, value: Any) -> str | None:
        if value is None and self.none:
            return None
        if isinstance(value, bool) or not isinstance(value, int) or not self.low <= value <= self.high:
            return f"expected an integer in {self.low}..{self.high}, got {value!r}"
        return None


@dataclass(frozen=True)
class Real:
    """A finite number in ``[low, high]`` (``low_open``/``high_open`` exclude an end); ``none=True`` allows None."""

    low: float
    high: float
    low_open: bool = False
    high_open: bool = False
    none: bool = False
    option: str = ""

    def problem(self, value: Any) -> str | None:
        if value is None and self.none:
            return None
        ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
        if ok:
            ok = (value > self.low if self.low_open else value >= self.low) and \
                 (value < self.high if self.high_open else value <= self.high)
        if not ok:
            return (f"expected a number in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}"
                    f"{')' if self.high_open else ']'}, got {value!r}")
        return None


@dataclass(frozen=True)
class Choice:
    """One of ``choices`` (strings)."""

    choices: Sequence[str]
    option: str = ""

    def problem(self, value: Any) -> str | None:
        if not isinstance(value, str) or value not in self.choices:
            return f"expected one of {', '.join(self.choices)}, got {value!r}"
        return None


@dataclass(frozen=True)
class Flag:
    """``True`` or ``False``."""

    option: str = ""

    def problem(self, value: Any) -> str | None:
        return None if isinstance(value, bool) else f"expected true or false, got {value!r}"


@dataclass(frozen=True)
class Names:
    """Distinct names, each one of ``choices`` (any non-empty string when ``choices`` is empty), at least ``least``."""

    choices: Sequence[str] = ()
    least: int = 1
    option: str = ""

    def problem(self, value: Any) -> str | None:
        names = list(value) if isinstance(value, (list, tuple)) else None
        if names is None or len(names) < self.least or len(set(names)) != len(names) or not all(
                isinstance(n, str) and n and (not self.choices or n in self.choices) for n in names):
            allowed = f" from {','.join(self.choices)}" if self.choices else ""
            got = ",".join(map(str, names)) if names is not None else repr(value)
            return f"expected distinct names{allowed}, got {got or 'none'}"
        return None


Spec = Int | Real | Choice | Flag | Names

# Bounds several configs share.
SEED = Int(0, MAX_SEED)                  # seeds every generator (python, numpy, torch)
WORKERS = Int(0, 256)                    # worker processes, 0 = in process
PROCESSES = Int(1, 256)                  # processes, at least one
THREADS = Int(0, 1024)                   # torch intra-op threads, 0 = torch's default
BATCH = Int(1, 65_536)                   # samples per forward pass
PIXELS = Int(8, 4096)                    # px, the side of a square network input


def check_options(cfg: Any, flags: bool = True, **specs: Spec) -> None:
    """Refuse the first attribute of ``cfg`` outside its spec.

    Args:
        cfg: the config (any object with the named attributes).
        flags: name an option by its command-line flag (``--batch-size``); ``False`` names it by its field
            (``batch_size``), for the configs of library objects no command sets directly.
        **specs: attribute name → its :class:`Int`, :class:`Real`, :class:`Choice`, :class:`Flag` or
            :class:`Names` spec, checked in the order given.

    Raises:
        ConfigError: ``--option: expected …, got …`` for the first value outside its spec.
    """
    for name, spec in specs.items():
        problem = spec.problem(getattr(cfg, name))
        if problem is not None:
            raise ConfigError(f"{spec.option or (option_name(name) if flags else name)}: {problem}")
