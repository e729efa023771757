"""datakit.options: the one check of a config's options (bounds stated in the message, bools never integers)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
from hypothesis import given, strategies as st

from datakit.errors import ConfigError
from datakit.options import MAX_SEED, SEED, Choice, Flag, Int, Names, Real, check_options


@dataclass
class _Cfg:
    batch_size: object = 8
    lr: object = 1e-3
    device: object = "cpu"
    resume: object = False
    heads: object = ("seg",)


def _check(**values: object) -> None:
    check_options(_Cfg(**values), batch_size=Int(1, 65_536), lr=Real(0, 10, low_open=True),
                  device=Choice(("auto", "cpu", "cuda")), resume=Flag(), heads=Names(("seg", "lead")))


@pytest.mark.parametrize("values, message", [
    ({"batch_size": 1_000_000_000}, "--batch-size: expected an integer in 1..65536, got 1000000000"),
    ({"batch_size": True}, "--batch-size: expected an integer in 1..65536, got True"),
    ({"batch_size": 2.0}, "--batch-size: expected an integer in 1..65536, got 2.0"),
    ({"lr": 1e300}, r"--lr: expected a number in \(0, 10\], got 1e\+300"),
    ({"lr": 0}, r"--lr: expected a number in \(0, 10\], got 0"),
    ({"lr": float("nan")}, r"--lr: expected a number in \(0, 10\], got nan"),
    ({"device": "tpu"}, "--device: expected one of auto, cpu, cuda, got 'tpu'"),
    ({"resume": "yes"}, "--resume: expected true or false, got 'yes'"),
    ({"heads": ("seg", "seg")}, "--heads: expected distinct names from seg,lead, got seg,seg"),
    ({"heads": ()}, "--heads: expected distinct names from seg,lead, got none"),
])
def test_each_kind_names_the_flag_and_the_bound(values: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        _check(**values)


def test_field_names_and_explicit_option_names() -> None:
    with pytest.raises(ConfigError, match=r"^history: expected an integer in 1..64, got 0$"):
        check_options(type("C", (), {"history": 0})(), False, history=Int(1, 64))
    with pytest.raises(ConfigError, match=r"^--route-length: "):
        check_options(type("C", (), {"route_length_m": -1.0})(), route_length_m=Real(1, 10, option="--route-length"))
    check_options(type("C", (), {"n": None})(), n=Int(1, 2, none=True))       # None allowed where asked for


@given(st.integers(min_value=-2**80, max_value=2**80))
def test_seed_bound_is_numpy_s(seed: int) -> None:
    ok = SEED.problem(seed) is None
    assert ok == (0 <= seed <= MAX_SEED)
    if ok:
        import numpy as np

        np.random.RandomState(seed)                 # every accepted seed seeds numpy's legacy generator


@given(st.floats(allow_nan=True, allow_infinity=True) | st.integers() | st.booleans())
def test_real_accepts_exactly_finite_numbers_in_range(value: float) -> None:
    spec = Real(0, 1, high_open=True)
    ok = not isinstance(value, bool) and math.isfinite(value) and 0 <= value < 1
    assert (spec.problem(value) is None) == ok
