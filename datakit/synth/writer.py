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
from typing import Any, Callable, Protocol

import cv2
import numpy as np

import datakit
from datakit.errors import ConfigError, OutputNotWritableError
from datakit.logs import logs_summary
from datakit.options import PROCESSES, SEED, Choice, Flag, Int, Real, check_options
from datakit.outputs import refuse_foreign
from datakit.schema import CAMERAS, EPISODE_FILE, MEASUREMENTS_DIR, RAW_SCHEMA_VERSION, SEG_MEMBER, F
from datakit.synth.autopilot import Autopilot, AutopilotConfig, SteerNoise
from datakit.synth.render import TRAIN_WEATHERS, Renderer, default_cameras
from datakit.synth.route import random_route
from datakit.synth.town import build_town
from datakit.synth.traffic import NPC, TrafficConfig
from datakit.synth.vehicle import Control
from datakit.synth.walkers import WalkerConfig
from datakit.synth.world import GEO_REFERENCE, World, WorldConfig

__all__ = ["SynthConfig", "EpisodeSummary", "SynthSummary", "EpisodeDriver", "DriverFactory", "episode_id",
           "make_episode", "synthesize", "encode_image", "BEHAVIORS", "COLLECTOR"]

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
    lead_start: float = 0.0           # [0, 1]: share of episodes that start behind a slower vehicle 6-30 m ahead
    #                                   in the ego's lane (lead-distance labels: 20 s episodes rarely catch up
    #                                   with a lead placed out of view)
    bend_start: float = 0.0           # [0, 1]: share of episodes whose route starts on a road into a bend (a
    #                                   corner without a junction: LANEFOLLOW, rare on random routes, where
    #                                   policies leave the road; docs/synth.md)
    overwrite: bool = False           # replace episode folders that already exist
    # on-policy data (DAgger): a trained policy drives, the autopilot labels every frame and takes over
    driver: str = ""                  # the driving policy's run (datakit train-apn); "" → the autopilot drives
    dagger_round: int = 0             # ≥ 1 with a driver: episodes synth_s{seed}_r{round}_e{NNNN}, own draws
    takeover_m: float = 0.8           # m off the lane centre at which the autopilot takes over
    takeover_s: float = 1.0           # s the autopilot drives once it took over
    driver_speed: float = 10.0 / 3.6  # m/s, the policy's fixed speed (the evaluation protocol); 0 → its speed head
    driver_hold: str = "all"          # what the policy's PID aims at: all | far | none (models.PIDConfig.hold;
    #                                   checked by the driver's factory, pipelines.drive.collect)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        check_options(self, episodes=Int(1, 100_000), frames=Int(1, 1_000_000), size=Int(16, 2048), seed=SEED,
                      fps=Real(0, 1000, low_open=True), towns=Int(1, 1000), jpeg_quality=Int(1, 100),
                      image_format=Choice(("jpg", "png"), option="--format"), workers=PROCESSES,
                      steer_noise=Real(0, 2), turn_bias=Real(0, 1, high_open=True), vehicles=Int(0, 60),
                      pedestrians=Int(0, 400), lead_start=Real(0, 1), bend_start=Real(0, 1), overwrite=Flag(),
                      dagger_round=Int(0, 999, option="--round"),
                      takeover_m=Real(0, 4, low_open=True), takeover_s=Real(0, 30), driver_speed=Real(0, 15))
        if (self.dagger_round == 0) != (not self.driver):
            raise ConfigError(f"--round: an on-policy round (1..999) goes with --driver, and only with it; got "
                              f"--round {self.dagger_round} and --driver {self.driver or '(none)'}")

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
    policy_frames: int = 0            # on-policy episodes: frames the policy drove (the rest: the expert took over)
    takeovers: int = 0                # on-policy episodes: how often the expert took over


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


def episode_id(seed: int, index: int, dagger_round: int = 0) -> str:
    """The folder name of episode ``index`` for ``seed``: ``synth_s{seed}_e{index:04d}``, or for on-policy round
    ``r`` ``synth_s{seed}_r{r}_e{index:04d}`` (no dots; a round's episodes sort after the expert's of the seed)."""
    return f"synth_s{seed}_e{index:04d}" if dagger_round == 0 else f"synth_s{seed}_r{dagger_round}_e{index:04d}"


def make_episode(cfg: SynthConfig, index: int) -> tuple[World, Autopilot, Renderer, dict[str, Any]]:
    """Build episode ``index``: its world, autopilot, renderer and episode.json metadata.

    The episode's random choices (town layout, weather, behaviour, route, start, traffic, light
    phases, sensor noise) all come from one generator seeded with ``(cfg.seed, index)``. Layouts
    and weathers are the training ones only: the evaluation town and weather are held out.
    """
    rng = np.random.default_rng([cfg.seed, index] if cfg.dagger_round == 0 else [cfg.seed, index, cfg.dagger_round])
    town = build_town(index % cfg.towns)
    weather = TRAIN_WEATHERS[int(rng.integers(len(TRAIN_WEATHERS)))]
    behavior = sorted(BEHAVIORS)[int(rng.integers(len(BEHAVIORS)))]
    pilot_cfg = BEHAVIORS[behavior]
    length = cfg.frames * cfg.dt * pilot_cfg.cruise_speed + 80.0
    bend_rng = np.random.default_rng([cfg.seed, index, 3, cfg.dagger_round])   # its own stream, as the lead's
    bends = town.bend_approaches() if cfg.bend_start and bend_rng.random() < cfg.bend_start else []
    start = bends[int(bend_rng.integers(len(bends)))] if bends else None
    route = random_route(town, rng, length, turn_bias=cfg.turn_bias, start=start)
    start_s = float(rng.uniform(1.0, 8.0))
    start_speed = float(rng.uniform(0.0, pilot_cfg.cruise_speed))
    world_cfg = WorldConfig(dt=cfg.dt, traffic=TrafficConfig(vehicles=cfg.vehicles),
                            walkers=WalkerConfig(count=cfg.pedestrians))
    lead_rng = np.random.default_rng([cfg.seed, index, 2, cfg.dagger_round])   # its own stream: the rest stays put
    npcs = None
    if cfg.vehicles and lead_rng.random() < cfg.lead_start:
        gap = float(lead_rng.uniform(6.0, 30.0))
        tone = lead_rng.integers(30, 230, 3)           # a body colour drawn as the traffic's (not one dark red)
        npcs = [NPC(s=start_s + gap, cruise=float(lead_rng.uniform(3.0, 0.8 * pilot_cfg.cruise_speed)),
                    speed=min(start_speed, 5.0), color=(int(tone[0]), int(tone[1]), int(tone[2])))]
    world = World(town, route, world_cfg, rng, npcs=npcs, start_s=start_s, start_speed=start_speed)
    cameras = default_cameras(cfg.size)
    renderer = Renderer(town, cameras, weather)
    meta = {
        "schema_version": RAW_SCHEMA_VERSION,
        "episode_id": episode_id(cfg.seed, index, cfg.dagger_round),
        "town": town.name,
        "weather": weather.name,
        "agent": "policy" if cfg.driver else "autopilot",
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


def _write_episode(cfg: SynthConfig, index: int, progress: Callable[[int], None] | None = None,
                   driver: "EpisodeDriver | None" = None) -> EpisodeSummary:
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # one core per episode; parallelism comes from --workers
    try:
        return _write_episode_single_thread(cfg, index, progress, driver)
    finally:
        cv2.setNumThreads(threads)


class _Takeover:
    """When the autopilot drives an on-policy episode: from the frame the car is ``takeover_m`` off its lane
    centre, for ``takeover_s`` (DAgger's expert intervention, so the episode keeps visiting useful states)."""

    def __init__(self, cfg: SynthConfig) -> None:
        self.cfg, self.until, self.count = cfg, -1.0, 0

    def expert_drives(self, world: World) -> bool:
        if abs(world.route_lateral) > self.cfg.takeover_m and world.time >= self.until:
            self.until = world.time + self.cfg.takeover_s
            self.count += 1
        return world.time < self.until


def _write_episode_single_thread(cfg: SynthConfig, index: int, progress: Callable[[int], None] | None,
                                 driver: "EpisodeDriver | None" = None) -> EpisodeSummary:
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
    lead_frames = stopped = policy_frames = 0
    noise = SteerNoise(cfg.steer_noise, np.random.default_rng([cfg.seed, index, 1]))
    takeover = _Takeover(cfg)
    if driver is not None:
        driver.reset(world)
    for t in range(cfg.frames):
        control = pilot(world)                 # the expert's control at every frame: the logged label
        obs = world.observation
        images = renderer.render(world)
        by_policy = driver is not None and not takeover.expert_drives(world)
        applied = driver.act(world, images).clipped() if by_policy else control.clipped()
        perturbation = noise(world.time, cfg.dt)
        if perturbation:
            applied = Control(applied.steer + perturbation, applied.throttle, applied.brake).clipped()
        stem = f"{t:06d}"
        for cam in CAMERAS:
            (tmp / cam / f"{stem}.{cfg.image_format}").write_bytes(encode_image(images[cam], cfg.image_format,
                                                                            cfg.jpeg_quality))
        (tmp / SEG_MEMBER / f"{stem}.png").write_bytes(encode_image(images[SEG_MEMBER], "png", 0))
        obs.control = control.clipped()
        record = obs.to_measurement()
        record[F.TARGET_SPEED] = round(pilot.target_speed, 6)
        if driver is not None:
            record[F.DRIVER] = "policy" if by_policy else "expert"
            policy_frames += by_policy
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
    if driver is not None:
        meta["synth"]["driver"] = {**driver.describe(), "dagger_round": cfg.dagger_round,
                                   "takeover_m": cfg.takeover_m, "takeover_s": cfg.takeover_s,
                                   "takeovers": takeover.count, "policy_frames": policy_frames}
    (tmp / EPISODE_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    return EpisodeSummary(name, meta["town"], meta["weather"], meta["behavior"], cfg.frames,
                          round(world.distance_m, 3), round(world.route.length, 3), world.completion,
                          world.infractions.to_dict(), dict(commands), dict(lights), lead_frames, stopped,
                          policy_frames, takeover.count)


class EpisodeDriver(Protocol):
    """What drives the ego of an on-policy episode (a trained policy: ``pipelines.drive.collect``).

    ``reset`` starts an episode in ``world``; ``act`` returns the control for the world's current frame from
    the rendered camera images (``{camera: BGR uint8}``); ``describe`` says what drives (``episode.json``).
    """

    def reset(self, world: World) -> None: ...

    def act(self, world: World, images: dict[str, np.ndarray]) -> Control: ...

    def describe(self) -> dict[str, Any]: ...


#: Builds the :class:`EpisodeDriver` of ``SynthConfig.driver`` (a picklable callable: workers build their own).
DriverFactory = Callable[[SynthConfig], EpisodeDriver]
_DRIVERS: dict[tuple[int, str], EpisodeDriver] = {}      # per process: one driver per factory, built once


def _driver(factory: DriverFactory | None, cfg: SynthConfig) -> EpisodeDriver | None:
    if factory is None:
        return None
    key = (id(type(factory)), repr(factory))
    if key not in _DRIVERS:
        _DRIVERS[key] = factory(cfg)
    return _DRIVERS[key]


def _worker(args: tuple[SynthConfig, int, DriverFactory | None]) -> EpisodeSummary:
    cfg, index, factory = args
    return _write_episode(cfg, index, None, _driver(factory, cfg))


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
    ids = [episode_id(cfg.seed, i, cfg.dagger_round) for i in range(cfg.episodes)]
    existing = [e for e in ids if (cfg.out / e).exists()]
    if existing and not cfg.overwrite:
        raise OutputNotWritableError(
            f"--out {cfg.out} already holds {len(existing)} of these episodes (e.g. {existing[0]}); "
            f"pass --overwrite to replace them or choose another --out/--seed")
    # --overwrite replaces only episodes synth wrote, and a killed run's temporaries of its own shape
    names = ids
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
def synthesize(cfg: SynthConfig, progress: Callable[[int], None] | None = None,
               driver: DriverFactory | None = None) -> SynthSummary:
    """Write ``cfg.episodes`` autopilot rollouts of ``cfg.frames`` frames into ``cfg.out``.

    Args:
        cfg: the options.
        progress: called with the number of frames just written (per frame with one worker,
            per episode with several).
        driver: builds what drives the ego when ``cfg.driver`` names a policy (the autopilot then only
            labels every frame and takes over when the car leaves its lane; ``pipelines.drive.collect``).

    Returns:
        A summary with one :class:`EpisodeSummary` per episode, in episode order.

    Raises:
        OutputNotWritableError: ``cfg.out`` is a file, cannot be written, or already holds these
            episodes and ``cfg.overwrite`` is False.
        ConfigError: ``cfg.driver`` is set and no ``driver`` factory is given.
    """
    if bool(cfg.driver) != (driver is not None):
        raise ConfigError(f"synth --driver {cfg.driver!r}: an on-policy episode needs the policy's driver (run it "
                          f"with the datakit command, which has the drive stack), and only then")
    _prepare_output(cfg)
    name = "config.json" if cfg.dagger_round == 0 else f"config-r{cfg.dagger_round}.json"   # each round its own
    (cfg.out / name).write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    start = time.perf_counter()
    summary = SynthSummary(cfg.out)
    if cfg.workers == 1 or cfg.episodes == 1:
        summary.episodes = [_write_episode(cfg, i, progress, _driver(driver, cfg)) for i in range(cfg.episodes)]
    else:
        results: dict[int, EpisodeSummary] = {}
        with mp.get_context("spawn").Pool(min(cfg.workers, cfg.episodes)) as pool:
            jobs = [(cfg, i, driver) for i in range(cfg.episodes)]
            for i, ep in zip(range(cfg.episodes), pool.imap(_worker, jobs)):
                results[i] = ep
                if progress is not None:
                    progress(ep.frames)
        summary.episodes = [results[i] for i in range(cfg.episodes)]
    summary.seconds = time.perf_counter() - start
    return summary
