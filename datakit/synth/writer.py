"""``datakit synth``: drive the autopilot through the town and write rollouts in the native layout.

Output (docs/raw-log-format.md, docs/synth.md)::

    OUT/
      config.json                      the resolved SynthConfig
      synth_s{seed}_e{NNNN}/
        episode.json
        rgb_front/000000.jpg  rgb_left/  rgb_right/  rgb_rear/
        seg_front/000000.png           uint8 CARLA tags
        measurements/000000.json

Every episode is a deterministic function of ``(seed, episode index)`` and the options, so the
same arguments give byte-identical files whatever ``workers`` is. An episode is written into a
hidden temporary folder and renamed when complete: a killed run leaves no partial episode under
its final name.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import shutil
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

import datakit
from datakit.logs import logs_summary
from datakit.outputs import refuse_foreign
from datakit.errors import ConfigError, OutputNotWritableError
from datakit.options import PROCESSES, SEED, Choice, Flag, Int, Real, check_options
from datakit.schema import CAMERAS, EPISODE_FILE, F, MEASUREMENTS_DIR, RAW_SCHEMA_VERSION, SEG_MEMBER
from datakit.synth.autopilot import Autopilot, AutopilotConfig, SteerNoise
from datakit.synth.render import TRAIN_WEATHERS, Renderer, default_cameras
from datakit.synth.route import random_route
from datakit.synth.town import build_town
from datakit.synth.traffic import TrafficConfig
from datakit.synth.vehicle import Control
from datakit.synth.walkers import WalkerConfig
from datakit.synth.world import GEO_REFERENCE, World, WorldConfig

__all__ = ["SynthConfig", "EpisodeSummary", "SynthSummary", "episode_id", "make_episode", "synthesize",
           "encode_image", "BEHAVIORS", "COLLECTOR"]

COLLECTOR = "datakit-synth"
# Behaviour presets of the autopilot (episode.json "behavior").
BEHAVIORS: dict[str, AutopilotConfig] = {
    "cautious": AutopilotConfig(cruise_speed=6.5, headway=1.8, min_gap=4.0),
    "normal": AutopilotConfig(cruise_speed=8.0, headway=1.2),
    "aggressive": AutopilotConfig(cruise_speed=9.5, headway=0.9, min_gap=2.5, stop_for_yellow=False),
}


@dataclass
class SynthConfig:
    """Options of ``datakit synth``."""

    out: Path                         # output folder (created); one sub-folder per episode
    episodes: int = 4                 # number of episodes
    frames: int = 100                 # frames per episode
    size: int = 256                   # px, width = height of every camera image
    seed: int = 0                     # ≥ 0; with the episode index it determines everything
    fps: float = 10.0                 # frames/s of the log (dt = 1/fps s)
    towns: int = 2                    # distinct town layouts; episode e drives in layout e % towns
    jpeg_quality: int = 90            # 1..100, for image_format "jpg"
    image_format: str = "jpg"         # "jpg" | "png" for the rgb_* cameras (segmentation is always PNG)
    workers: int = 1                  # processes over episodes (output does not depend on it)
    steer_noise: float = 0.0          # 1/s, steering perturbations injected (logged control stays clean); 0 off
    turn_bias: float = 0.0            # [0, 1): routes weight going straight at a junction by 1 - bias (more turns)
    vehicles: int = 6                 # other vehicles alive around the ego (ahead, oncoming, crossing); more
                                      # traffic, more stopped frames (docs/synth.md, "Training data")
    pedestrians: int = 80             # pedestrians on the town's sidewalks
    overwrite: bool = False           # replace episode folders that already exist

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        check_options(self, episodes=Int(1, 100_000), frames=Int(1, 1_000_000), size=Int(16, 2048), seed=SEED,
                      fps=Real(0, 1000, low_open=True), towns=Int(1, 1000), jpeg_quality=Int(1, 100),
                      image_format=Choice(("jpg", "png"), option="--format"), workers=PROCESSES,
                      steer_noise=Real(0, 2), turn_bias=Real(0, 1, high_open=True), vehicles=Int(0, 60),
                      pedestrians=Int(0, 400), overwrite=Flag())

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["out"] = str(self.out)
        return d


@dataclass
class EpisodeSummary:
    """What one episode contains and how the autopilot did."""

    episode_id: str
    town: str
    weather: str
    behavior: str
    frames: int
    distance_m: float                 # m driven
    route_length_m: float             # m
    route_completion: float           # fraction of the route driven, [0, 1]
    infractions: dict[str, int]
    commands: dict[int, int]          # RoadOption → frames
    lights: dict[str, int]            # light state → frames
    lead_frames: int                  # frames with a lead vehicle within range
    stopped_frames: int = 0           # frames at which the ego stands (speed < 0.1 m/s)


@dataclass
class SynthSummary:
    """Result of :func:`synthesize`."""

    out: Path
    episodes: list[EpisodeSummary] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def frames(self) -> int:
        return sum(e.frames for e in self.episodes)

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def line(self) -> str:
        """The final summary line of the CLI."""
        commands: Counter[int] = Counter()
        infractions: Counter[str] = Counter()
        for e in self.episodes:
            commands.update(e.commands)
            infractions.update(e.infractions)
        inf = sum(infractions.get(k, 0) for k in ("collisions", "red_lights", "off_road", "lane_invasions",
                                                    "route_deviations"))
        stopped = sum(e.stopped_frames for e in self.episodes) / max(self.frames, 1)
        return (f"synthesised {self.frames:,} frames in {len(self.episodes)} episodes to {self.out} "
                f"({self.frames_per_s:.0f} frames/s; commands {dict(sorted(commands.items()))}; "
                f"stopped {stopped:.0%}; autopilot infractions: {inf})")


def episode_id(seed: int, index: int) -> str:
    """The folder name of episode ``index`` for ``seed``: ``synth_s{seed}_e{index:04d}`` (no dots)."""
    return f"synth_s{seed}_e{index:04d}"


def make_episode(cfg: SynthConfig, index: int) -> tuple[World, Autopilot, Renderer, dict[str, Any]]:
    """Build episode ``index``: its world, autopilot, renderer and episode.json metadata.

    The episode's random choices (town layout, weather, behaviour, route, start, traffic, light
    phases, sensor noise) all come from one generator seeded with ``(cfg.seed, index)``. Layouts
    and weathers are the training ones only: the evaluation town and weather are held out.
    """
    rng = np.random.default_rng([cfg.seed, index])
    town = build_town(index % cfg.towns)
    weather = TRAIN_WEATHERS[int(rng.integers(len(TRAIN_WEATHERS)))]
    behavior = sorted(BEHAVIORS)[int(rng.integers(len(BEHAVIORS)))]
    pilot_cfg = BEHAVIORS[behavior]
    length = cfg.frames * cfg.dt * pilot_cfg.cruise_speed + 80.0
    route = random_route(town, rng, length, turn_bias=cfg.turn_bias)
    start_s = float(rng.uniform(1.0, 8.0))
    start_speed = float(rng.uniform(0.0, pilot_cfg.cruise_speed))
    world_cfg = WorldConfig(dt=cfg.dt, traffic=TrafficConfig(vehicles=cfg.vehicles),
                            walkers=WalkerConfig(count=cfg.pedestrians))
    world = World(town, route, world_cfg, rng, start_s=start_s, start_speed=start_speed)
    cameras = default_cameras(cfg.size)
    renderer = Renderer(town, cameras, weather)
    meta = {
        "schema_version": RAW_SCHEMA_VERSION,
        "episode_id": episode_id(cfg.seed, index),
        "town": town.name,
        "weather": weather.name,
        "agent": "autopilot",
        "behavior": behavior,
        "dt": cfg.dt,
        "fps": cfg.fps,
        "geo_reference": dict(GEO_REFERENCE),
        "cameras": {c.name: c.to_dict() for c in cameras},
        "collector": {"name": COLLECTOR, "version": datakit.__version__},
        "frames": cfg.frames,
    }
    return world, Autopilot(pilot_cfg), renderer, meta


def encode_image(image: np.ndarray, ext: str, quality: int) -> bytes:
    """A rendered image as the writer stores it: JPEG at ``quality`` (``ext="jpg"``), or PNG (fast level 1)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buf = cv2.imencode(f".{ext}", image, params)
    assert ok, f"OpenCV failed to encode a {image.shape} image as {ext}"
    return buf.tobytes()


def _write_episode(cfg: SynthConfig, index: int, progress: Callable[[int], None] | None = None) -> EpisodeSummary:
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # one core per episode; parallelism comes from --workers
    try:
        return _write_episode_single_thread(cfg, index, progress)
    finally:
        cv2.setNumThreads(threads)


def _write_episode_single_thread(cfg: SynthConfig, index: int,
                                 progress: Callable[[int], None] | None) -> EpisodeSummary:
    world, pilot, renderer, meta = make_episode(cfg, index)
    name = meta["episode_id"]
    final = cfg.out / name
    tmp = cfg.out / f".{name}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    folders = [*CAMERAS, SEG_MEMBER, MEASUREMENTS_DIR]
    for sub in folders:
        (tmp / sub).mkdir(parents=True)
    commands: Counter[int] = Counter()
    lights: Counter[str] = Counter()
    lead_frames = stopped = 0
    noise = SteerNoise(cfg.steer_noise, np.random.default_rng([cfg.seed, index, 1]))
    for t in range(cfg.frames):
        control = pilot(world)
        obs = world.observation
        applied = control.clipped()
        perturbation = noise(world.time, cfg.dt)
        if perturbation:
            applied = Control(applied.steer + perturbation, applied.throttle, applied.brake).clipped()
        images = renderer.render(world)
        stem = f"{t:06d}"
        for cam in CAMERAS:
            (tmp / cam / f"{stem}.{cfg.image_format}").write_bytes(encode_image(images[cam], cfg.image_format,
                                                                            cfg.jpeg_quality))
        (tmp / SEG_MEMBER / f"{stem}.png").write_bytes(encode_image(images[SEG_MEMBER], "png", 0))
        obs.control = control.clipped()
        record = obs.to_measurement()
        (tmp / MEASUREMENTS_DIR / f"{stem}.json").write_text(json.dumps(record, separators=(",", ":")))
        commands[record[F.COMMAND]] += 1
        lights[obs.light_state] += 1
        lead_frames += obs.lead_distance is not None
        stopped += obs.ego.speed < 0.1
        if t + 1 < cfg.frames:
            world.step(applied)   # the log above keeps the autopilot's own control (recovery targets)
        if progress is not None:
            progress(1)
    meta["synth"] = {"seed": cfg.seed, "episode_index": index, "steer_noise": cfg.steer_noise,
                     "route_length_m": round(world.route.length, 3), "route_completion": round(world.completion, 6),
                     "infractions": world.infractions.to_dict()}
    (tmp / EPISODE_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    return EpisodeSummary(name, meta["town"], meta["weather"], meta["behavior"], cfg.frames,
                          round(world.distance_m, 3), round(world.route.length, 3), world.completion,
                          world.infractions.to_dict(), dict(commands), dict(lights), lead_frames, stopped)


def _worker(args: tuple[SynthConfig, int]) -> EpisodeSummary:
    return _write_episode(*args)


def _prepare_output(cfg: SynthConfig) -> None:
    if cfg.out.exists() and not cfg.out.is_dir():
        raise OutputNotWritableError(f"--out {cfg.out} is a file; expected a folder (it is created if missing)")
    try:
        cfg.out.mkdir(parents=True, exist_ok=True)
        probe = cfg.out / ".synth-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise OutputNotWritableError(f"--out {cfg.out}: cannot create or write the folder ({e.strerror})") from e
    existing = [episode_id(cfg.seed, i) for i in range(cfg.episodes) if (cfg.out / episode_id(cfg.seed, i)).exists()]
    if existing and not cfg.overwrite:
        raise OutputNotWritableError(
            f"--out {cfg.out} already holds {len(existing)} of these episodes (e.g. {existing[0]}); "
            f"pass --overwrite to replace them or choose another --out/--seed")
    # --overwrite replaces only episodes synth wrote, and a killed run's temporaries of its own shape
    names = [episode_id(cfg.seed, i) for i in range(cfg.episodes)]
    refuse_foreign(cfg.out, [cfg.out / n for n in existing if not _own_episode(cfg.out / n)], "replace episodes")
    refuse_foreign(cfg.out, [t for n in names if (t := cfg.out / f".{n}.partial").exists() and not _own_partial(t)],
                   "clear unfinished episodes")


_EPISODE_PARTS = frozenset((*CAMERAS, SEG_MEMBER, MEASUREMENTS_DIR, EPISODE_FILE))


def _own_episode(folder: Path) -> bool:
    """True for an episode folder ``datakit synth`` wrote (its episode.json says so, under this id)."""
    try:
        meta = json.loads((folder / EPISODE_FILE).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and isinstance(meta.get("synth"), dict) and meta.get("episode_id") == folder.name \
        and _own_partial(folder)


def _own_partial(folder: Path) -> bool:
    """True for a folder holding nothing but the parts of an episode synth writes."""
    return folder.is_dir() and all(p.name in _EPISODE_PARTS for p in folder.iterdir())


@logs_summary
def synthesize(cfg: SynthConfig, progress: Callable[[int], None] | None = None) -> SynthSummary:
    """Write ``cfg.episodes`` autopilot rollouts of ``cfg.frames`` frames into ``cfg.out``.

    Args:
        cfg: the options.
        progress: called with the number of frames just written (per frame with one worker,
            per episode with several).

    Returns:
        A summary with one :class:`EpisodeSummary` per episode, in episode order.

    Raises:
        OutputNotWritableError: ``cfg.out`` is a file, cannot be written, or already holds these
            episodes and ``cfg.overwrite`` is False.
    """
    _prepare_output(cfg)
    (cfg.out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    start = time.perf_counter()
    summary = SynthSummary(cfg.out)
    if cfg.workers == 1 or cfg.episodes == 1:
        summary.episodes = [_write_episode(cfg, i, progress) for i in range(cfg.episodes)]
    else:
        results: dict[int, EpisodeSummary] = {}
        with mp.get_context("spawn").Pool(min(cfg.workers, cfg.episodes)) as pool:
            jobs = [(cfg, i) for i in range(cfg.episodes)]
            for i, ep in zip(range(cfg.episodes), pool.imap(_worker, jobs)):
                results[i] = ep
                if progress is not None:
                    progress(ep.frames)
        summary.episodes = [results[i] for i in range(cfg.episodes)]
    summary.seconds = time.perf_counter() - start
    return summary
