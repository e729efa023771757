"""The study's presets: how big each stage is, from a seconds-long test to the paper's protocol.

Every preset documents its image size, frames, epochs and routes (``docs/study.md`` lists them in a
table). ``micro`` is what the test suite runs; ``tiny`` is ``make demo`` (the whole pipeline on 2 cores
in at most 10 minutes); ``small`` ranks the cells over three seeds on 2 cores in at most 2 hours; ``paper``
is the paper's protocol (256 px, 100 epochs, 15 routes of 0.65 km with 20 vehicles and 20 pedestrians,
3 seeds) and wants a GPU.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from datakit.errors import ConfigError

__all__ = ["Preset", "PRESETS", "preset"]


@dataclass(frozen=True)
class Preset:
    """The sizes of one study."""

    name: str
    description: str
    # data (synthetic town; unused with --dataset)
    episodes: int                      # training episodes (their towns and weathers: the training ones)
    frames: int                        # frames per episode (10 Hz)
    camera_px: int                     # px, the logged camera side
    towns: int                         # training town layouts
    turn_bias: float                   # [0, 1): routes turn more (docs/synth.md)
    steer_noise: float                 # 1/s steering perturbations (recovery data)
    vehicles: int                      # traffic around the ego while logging
    lead_start: float                  # share of episodes that start behind a slower lead 6-30 m ahead
    bend_start: float                  # share of episodes whose route starts on a road into a bend
    val_fraction: float                # share of episodes held out for validation
    # networks and training
    size: int                          # px the networks read (gray, square)
    history: int                       # MPN window (frames)
    mpn_residual: bool                 # the MPN decodes the change from the last frame (MPNConfig.residual)
    frame_skip: int                    # logged frames between window frames
    perception_epochs: int             # MPN and DPN epochs
    perception_steps: int              # cap on their optimiser steps (0: none)
    dpn_steps: int                     # the DPN's own cap (0: perception_steps): a DPN step costs ~⅓ of an MPN's
    policy_epochs: int                 # train-apn epochs
    policy_steps: int                  # cap on their optimiser steps (0: none)
    batch_size: int                    # windows per step (perception); the policy uses 2×
    perception_lr: float               # MPN and DPN peak learning rate (authors: 1e-3)
    mpn_lr: float                      # the MPN's own (0: perception_lr): a residual MPN's few steps beat copying
    #                                    the last frame at 3e-4 and only tie it at 1e-3 (docs/study.md)
    policy_lr: float                   # train-apn peak learning rate (authors: 1e-4 over 100 epochs)
    narrow_brn: bool                   # a narrow BRN (stem 16, widths 32..256) instead of the paper's
    brn_frames: int                    # frames the BRN stacks, ≤ history (the paper: 3; the authors' code: 1)
    grid_brn: str                      # train | init | freeze: the BRN of the MPN/DPN runs (docs/training.md)
    combos: tuple[str, ...]            # combinations trained (the BRN alone is always one of them)
    merges: tuple[str, ...]            # merges of every combination with more than one embedding
    seeds: int                         # training seeds per cell (1337, 1338, …)
    # on-policy data (DAgger): the first seed's BRN-only policy drives, the autopilot labels and takes over
    dagger_rounds: int                 # rounds (0: none); each collects, re-ingests and retrains the grid
    dagger_episodes: int               # episodes each round collects (frames: the preset's)
    dagger_epochs: int                 # train-apn epochs of each round's grid (its BRN warm-started)
    # evaluation
    routes: int                        # closed-loop routes per policy and evaluation seed (paper: 15)
    eval_seeds: int                    # evaluation seeds (route sets, traffic, noise): 0, 1, …
    route_length_m: float              # m, at least (paper: ≈ 650)
    traffic: int                       # vehicles and pedestrians each (paper: 20 and 20)
    max_frames: int                    # cap on the steps of a route (0: the time budget alone)
    target_speed: float                # m/s, the table's protocol for policies and baselines (authors: 10 km/h)
    speed_head_seeds: int              # evaluation seeds whose routes every policy also drives at its speed
    #                                    head's speed (a second column; 0: none)
    ablate_windows: int                # validation windows ablated (0: all)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["combos"], d["merges"] = list(self.combos), list(self.merges)
        return d


_ALL = ("brn", "mpn+brn", "dpn+brn", "mpn+dpn+brn")

# make demo; `small` is tiny's networks on more data, seeds and routes
_TINY = Preset("tiny", "make demo: the whole pipeline on 2 CPU cores in ≤ 10 minutes; a smoke test of the method",
        episodes=16, frames=200, camera_px=64, towns=2, turn_bias=0.6, steer_noise=0.3, vehicles=4,
        lead_start=0.5, bend_start=0.0, val_fraction=0.2, size=64, history=3, mpn_residual=True, frame_skip=2,
        perception_epochs=3, perception_steps=80, dpn_steps=240, mpn_lr=3e-4,
        policy_epochs=12, policy_steps=0, batch_size=32, perception_lr=1e-3, policy_lr=1e-3, narrow_brn=True,
        brn_frames=1, grid_brn="freeze",
        combos=_ALL, merges=("conv",), seeds=1, dagger_rounds=2, dagger_episodes=8, dagger_epochs=6,
        routes=8, eval_seeds=2, route_length_m=250.0, traffic=8, max_frames=0, target_speed=10.0 / 3.6,
        speed_head_seeds=1, ablate_windows=0)

PRESETS: dict[str, Preset] = {p.name: p for p in (
    Preset("micro", "the test suite: every stage for a few seconds each, numbers meaningless",
           episodes=3, frames=30, camera_px=32, towns=1, turn_bias=0.5, steer_noise=0.0, vehicles=2,
           lead_start=0.5, bend_start=0.0, val_fraction=0.34, size=32, history=3, mpn_residual=True, frame_skip=1,
           perception_epochs=1, perception_steps=2, dpn_steps=0, mpn_lr=0.0,
           policy_epochs=1, policy_steps=2, batch_size=8, perception_lr=1e-3, policy_lr=1e-3, narrow_brn=True,
           brn_frames=1, grid_brn="freeze",
           combos=("brn", "mpn+dpn+brn"), merges=("conv",), seeds=1, dagger_rounds=1, dagger_episodes=1,
           dagger_epochs=1, routes=1, eval_seeds=1, route_length_m=120.0, traffic=2, max_frames=60,
           target_speed=10.0 / 3.6, speed_head_seeds=1, ablate_windows=16),
    _TINY,
    replace(_TINY, name="small", description="the ranking on 2 CPU cores in ≤ 2 hours (70 min measured): tiny's "
            "networks on 6× the data, three seeds, 10 routes of 400 m × 2 evaluation seeds",
            episodes=96, towns=3, val_fraction=0.15, perception_steps=200, dpn_steps=600, seeds=3,
            dagger_episodes=16, routes=10, route_length_m=400.0, traffic=12),
    Preset("paper", "the paper's protocol: 256 px, 100 epochs, 15 routes of 0.65 km, 20 + 20 actors (wants a GPU)",
           episodes=300, frames=1000, camera_px=256, towns=4, turn_bias=0.5, steer_noise=0.3, vehicles=6,
           lead_start=0.0, bend_start=0.0, val_fraction=0.1, size=256, history=3, mpn_residual=False, frame_skip=4,
           perception_epochs=100, perception_steps=0, dpn_steps=0, mpn_lr=0.0,
           policy_epochs=100, policy_steps=0, batch_size=64, perception_lr=1e-3, policy_lr=1e-4, narrow_brn=False,
           brn_frames=3, grid_brn="init",
           combos=_ALL, merges=("conv", "convex", "stack", "attention"), seeds=3, dagger_rounds=0, dagger_episodes=0,
           dagger_epochs=0, routes=15, eval_seeds=2, route_length_m=650.0, traffic=20, max_frames=0,
           target_speed=10.0 / 3.6, speed_head_seeds=2, ablate_windows=0),
)}


def preset(name: str, seeds: int | None = None, brn_frames: int | None = None) -> Preset:
    """The preset ``name``, with ``seeds`` training seeds per cell and a ``brn_frames`` frame stack when given.

    Raises:
        ConfigError: an unknown preset, a seed count below 1, or a frame stack outside 1..the MPN's window.
    """
    if name not in PRESETS:
        raise ConfigError(f"--preset: expected one of {', '.join(PRESETS)}, got {name!r}")
    if seeds is not None and (not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1):
        raise ConfigError(f"--seeds: expected a count ≥ 1, got {seeds!r}")
    p = PRESETS[name]
    if brn_frames is not None and (not isinstance(brn_frames, int) or isinstance(brn_frames, bool)
                                   or not 1 <= brn_frames <= p.history):
        raise ConfigError(f"--brn-frames: expected 1..{p.history} (the {name} preset's MPN window: one image window "
                          f"serves both in closed loop), got {brn_frames!r}")
    return replace(p, **{k: v for k, v in (("seeds", seeds), ("brn_frames", brn_frames)) if v is not None})
