"""Policy runs for the closed-loop tests: a tiny MPN + BRN ensemble (32 px, window of 2 frames 2 apart) trained
two steps on the tiny dataset, in the train-apn run format (``policies.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.pipelines.evaluate.policies import make_policy_run


@pytest.fixture(scope="session")
def policy_run(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``runs/mpn+brn-tiny``: MPN + BRN, conv merge, speed head, history 2, frame skip 2, two Adam steps."""
    root = tmp_path_factory.mktemp("policy")
    return make_policy_run(tiny_dataset, root / "mpn+brn-tiny", combo="mpn+brn", history=2, frame_skip=2, steps=2)
