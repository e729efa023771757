"""Driving routes to their end: K routes step together in one process, each written as a route directory.

:func:`drive_routes` keeps K slots busy with routes from a job stream: every step it renders the front camera
of each live route (when the driver looks), asks the driver for all K decisions at once (the policy: one
batched forward), steps each world and checks how the route ends:

=================  =====================================================================================
``end``            when (checked in this order after every step)
=================  =====================================================================================
``collision``      a collision with a vehicle or a static object is logged (the paper's termination;
                   ``stop_on_terminal``); a pedestrian collision is counted and the route goes on
``off_road``       an off-road event is logged (the paper's termination)
``goal``           the front bumper reached 1 m before the route's end (``world.done``)
``route_deviation`` the ego is more than 4 m from its route (it took another road)
``blocked``        no route progress (≥ 0.5 m) for ``blocked_s`` (60 s); a ``blocked`` event is logged
``timeout``        ``Scenario.max_frames`` steps ((route length / 1 m/s + 60 s) / dt), or ``max_frames``
``agent_error``    the driver raised for this route (the exception's first line is the ``failure``)
=================  =====================================================================================

A route directory is written into ``.<name>.partial/`` and renamed when complete, ``route.json`` last, so a
killed drive leaves no half route under its final name (and a resumed one skips finished routes).
"""

from __future__ import annotations

import os
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping

import numpy as np

from datakit.outputs import remove_own
from datakit.synth import Control, Renderer, Scenario, World, is_terminal, render_many, weather_named
from datakit.synth.render import CameraSpec
from datakit.synth.scenario import town_by_name
from datakit.synth.world import GEO_REFERENCE
from pipelines.drive.agent import Agent, AgentConfig, AgentInput
from pipelines.drive.baselines import Decision, Driver
from pipelines.drive.record import VIDEO_FILE, VideoRecorder, overlay, write_topdown
from pipelines.policy import FRONT, FrontCamera, Policy
from pipelines.scoring.routelog import (
    EVENTS_FILE,
    ROUTE_FILE,
    TOPDOWN_FILE,
    Event,
    RouteRecord,
    parse_event,
    write_events,
    write_route_record,
)

__all__ = ["EndRules", "EndMonitor", "RouteJob", "RouteResult", "RecordConfig", "PolicyDriver", "drive_routes",
           "ROUTE_FILES", "BLOCKED_MIN_PROGRESS_M", "front_camera_spec"]

BLOCKED_MIN_PROGRESS_M = 0.5     # m of route progress that resets the blocked clock
# Everything a route directory may hold (what a resume or an overwrite may delete).
ROUTE_FILES = (ROUTE_FILE, EVENTS_FILE, TOPDOWN_FILE, *VIDEO_FILE.values())


@dataclass(frozen=True)
class EndRules:
    """When a route ends besides reaching its goal (``docs/evaluation.md`` § drive)."""

    blocked_s: float = 60.0           # s without route progress → blocked
    stop_on_terminal: bool = True     # end at the first off-road / vehicle or static collision (the paper)
    end_on_route_deviation: bool = True   # end when the ego leaves its route (leaderboard)
    max_frames: int = 0               # steps, a cap below the scenario's own timeout (0: none)


@dataclass(frozen=True)
class RecordConfig:
    """What ``--record`` writes."""

    video: bool = True                # front camera with the overlay (drivers with a camera)
    topdown: bool = True              # topdown.png
    fmt: str = "mp4"                  # mp4 | gif
    scale: int = 4                    # video frames are this many times the camera size


@dataclass(frozen=True)
class RouteJob:
    """One route to drive and where its directory goes."""

    scenario: Scenario
    route: str                        # route id of the logs ("r07")
    seed: int                         # the evaluation seed
    out: Path                         # the route directory (final name)


@dataclass(frozen=True)
class RouteResult:
    """What a finished route reports back (the files hold the rest)."""

    out: Path
    end: str
    steps: int
    seconds: float                    # wall time driving it
    completion: float                 # [0, 1]


def front_camera_spec(camera: FrontCamera) -> CameraSpec:
    """The synthetic town's camera for a logged front camera (same size, fov, mount)."""
    return CameraSpec(FRONT, camera.width, camera.height, camera.fov, camera.x, camera.y, camera.z, camera.roll,
                      camera.pitch, camera.yaw)


class PolicyDriver(Driver):
    """A trained policy in the synthetic town: the agent fed the rendered camera and the world's record."""

    def __init__(self, policy: Policy, cfg: AgentConfig, slots: int) -> None:
        self.name = policy.name
        self.policy, self.cfg = policy, cfg
        policy.camera.require_mount(str(policy.run), "the closed loop cannot render the camera it was trained on")
        self.camera = front_camera_spec(policy.camera)
        self.camera_doc = policy.camera.to_dict()
        self.agent = Agent(policy, cfg, slots)

    def reset(self, slot: int, world: World) -> None:
        self.agent.reset(slot, GEO_REFERENCE)

    def act(self, worlds: Mapping[int, World], images: Mapping[int, np.ndarray]) -> dict[int, Decision | Exception]:
        inputs = {slot: AgentInput(images[slot], w.observation.to_measurement(), w.observation.command)
                  for slot, w in worlds.items()}
        errors: dict[int, Exception] = {}
        out: dict[int, Decision | Exception] = {}
        for slot, o in self.agent.step(inputs, errors).items():
            out[slot] = Decision(Control(o.steer, o.throttle, o.brake), o.waypoints, o.target_speed)
        out.update(errors)
        return out

    def settings(self) -> dict[str, Any]:
        return {**self.policy.describe(), "target_speed": self.cfg.target_speed, "max_speed": self.cfg.max_speed,
                "jpeg_quality": self.cfg.jpeg_quality, "precision": self.cfg.precision}


@dataclass
class _Run:
    """A route in progress in one slot."""

    job: RouteJob
    world: World
    tmp: Path
    renderer: Renderer | None
    video: VideoRecorder | None
    monitor: EndMonitor
    started: float
    path: list[tuple[float, float]] = field(default_factory=list)
    error: Exception | None = None     # the driver failed to start this route (it ends as agent_error)


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:300]}" if text else type(e).__name__


class EndMonitor:
    """Watches one route's world after each step and says whether, and how, the route ends (table above).

    Args:
        world: the route's world (at frame 0).
        rules: the end rules.
        max_frames: the route's step budget (``Scenario.max_frames``, capped by ``rules.max_frames``).
    """

    def __init__(self, world: World, rules: EndRules, max_frames: int) -> None:
        self.world, self.rules, self.max_frames = world, rules, max_frames
        self.seen = len(world.event_log)               # events of world.event_log already looked at
        self.mark_m, self.mark_t = world.progress_m, world.time   # progress at the last reset of the blocked clock
        self.events: list[Event] = []                  # events the monitor adds (blocked, timeout)

    def check(self) -> tuple[str, str | None] | None:
        """``(end, failure text)`` when the route ends after this step, else None."""
        w, rules = self.world, self.rules
        new = w.event_log[self.seen:]
        self.seen = len(w.event_log)
        if rules.stop_on_terminal:
            for e in new:
                if is_terminal(e):
                    if e.kind == "off_road":
                        return "off_road", f"off road at t={e.t:.1f} s"
                    what = f"{e.actor_type} {e.actor_id}" if e.actor_id is not None else e.actor_type
                    return "collision", f"collision with {what} at t={e.t:.1f} s"
        if w.done:
            return "goal", None
        if rules.end_on_route_deviation and any(e.kind == "route_deviation" for e in new):
            return "route_deviation", f"more than {w.cfg.route_tolerance_m:g} m from the route at t={w.time:.1f} s"
        if w.progress_m >= self.mark_m + BLOCKED_MIN_PROGRESS_M:
            self.mark_m, self.mark_t = w.progress_m, w.time
        if w.time - self.mark_t >= rules.blocked_s - 1e-9:
            self.events.append(_world_event(w, "blocked"))
            return "blocked", f"no route progress for {rules.blocked_s:g} s"
        if w.frame >= self.max_frames:
            self.events.append(_world_event(w, "timeout"))
            return "timeout", f"time budget of {self.max_frames} steps ({self.max_frames * w.cfg.dt:.0f} s) ran out"
        return None


def _world_event(w: World, kind: str) -> Event:
    return Event(t=round(w.time, 6), frame=w.frame, x=round(w.ego.x, 3), y=round(w.ego.y, 3), kind=kind)


def _events_of(run: _Run) -> list[Event]:
    out = []
    for e in run.world.event_log:
        event, problems = parse_event(e.to_dict())
        assert event is not None, problems          # the world's log is in the format by construction
        out.append(event)
    return out + run.monitor.events


def _start(job: RouteJob, driver: Driver, slot: int, rules: EndRules, record: RecordConfig | None) -> _Run:
    sc = job.scenario
    tmp = job.out.parent / f".{job.out.name}.partial"
    remove_own(tmp)                    # an earlier pass's leftover (a link there is left alone, and mkdir fails)
    tmp.mkdir(parents=True)
    world = sc.world()
    renderer = None
    if driver.camera is not None:
        # a fresh renderer per route: its caches depend on where it has been, a route's pictures must not
        renderer = Renderer(town_by_name(sc.town), [driver.camera], weather_named(sc.weather), seg_camera=None)
    video = None
    if record is not None and record.video and driver.camera is not None:
        video = VideoRecorder(tmp / VIDEO_FILE[record.fmt], record.fmt, 1.0 / sc.dt)
    max_frames = min(sc.max_frames, rules.max_frames) if rules.max_frames > 0 else sc.max_frames
    run = _Run(job=job, world=world, tmp=tmp, renderer=renderer, video=video,
               monitor=EndMonitor(world, rules, max_frames), started=time.perf_counter(),
               path=[(world.ego.x, world.ego.y)])
    try:
        driver.reset(slot, world)
    except Exception as e:
        run.error = e
    return run


def _finish(run: _Run, driver: Driver, end: str, failure: str | None, record: RecordConfig | None) -> RouteResult:
    w, job = run.world, run.job
    if run.video is not None:
        run.video.close()
    events = _events_of(run)
    write_events(run.tmp / EVENTS_FILE, events)
    planned = w.goal_s - w.start_s
    if record is not None and record.topdown:
        title = f"{driver.name} {job.route} s{job.seed}: {end}, RC {100 * w.completion:.0f} %"
        write_topdown(run.tmp / TOPDOWN_FILE, w.town, w.route.xy, run.path, [e.to_dict() for e in events], title)
    sc = job.scenario
    record_ = RouteRecord(route=job.route, seed=job.seed, town=sc.town, weather=sc.weather,
                          planned_length_m=round(planned, 3), completed_m=round(w.completion * planned, 3),
                          driven_m=round(w.distance_m, 3), duration_s=round(w.time, 6), end=end, policy=driver.name,
                          failure=failure, extra={"frames": w.frame, "max_frames": run.monitor.max_frames,
                                                  "scenario": sc.index, "world_seed": sc.seed,
                                                  "route_length_m": sc.route_length_m,
                                                  "route_completion": round(w.completion, 6),
                                                  "place": w.route.place_at(w.route_s)})
    write_route_record(run.tmp / ROUTE_FILE, record_)
    remove_own(job.out)                # an unfinished directory of an earlier pass (no route.json): replace it
    os.replace(run.tmp, job.out)
    return RouteResult(out=job.out, end=end, steps=w.frame, seconds=time.perf_counter() - run.started,
                       completion=w.completion)


def drive_routes(driver: Driver, jobs: Iterable[RouteJob], slots: int, rules: EndRules = EndRules(),
                 record: RecordConfig | None = None, on_done: Callable[[RouteResult], None] | None = None,
                 on_steps: Callable[[int], None] | None = None) -> list[RouteResult]:
    """Drive every job to its end, ``slots`` routes at a time; each is written as its route directory.

    Args:
        driver: who drives (a policy or a baseline).
        jobs: the routes; consumed lazily (a slot takes the next job when its route ends).
        slots: K, routes stepping together (the driver must have been built for K slots).
        rules: episode-end rules.
        record: what to record, or None.
        on_done: called with each finished route.
        on_steps: called after each step with the number of route-steps just taken.

    Returns:
        The finished routes, in the order they finished.
    """
    stream: Iterator[RouteJob] = iter(jobs)
    active: dict[int, _Run] = {}
    free = deque(range(slots))
    done: list[RouteResult] = []

    def end(slot: int, reason: str, failure: str | None) -> None:
        result = _finish(active.pop(slot), driver, reason, failure, record)
        free.append(slot)
        done.append(result)
        if on_done is not None:
            on_done(result)

    exhausted = False
    while True:
        while free and not exhausted:
            job = next(stream, None)
            if job is None:
                exhausted = True
                break
            slot = free.popleft()
            active[slot] = _start(job, driver, slot, rules, record)
            if active[slot].error is not None:
                end(slot, "agent_error", _first_line(active[slot].error))
        if not active:                 # every slot free after taking jobs: the stream is exhausted
            return done
        slots_now = sorted(active)
        seeing = [s for s in slots_now if active[s].renderer is not None]   # rendered together: one paint
        images = {s: frame[FRONT] for s, frame in
                  zip(seeing, render_many([(active[s].renderer, active[s].world) for s in seeing]))}
        try:
            decisions = driver.act({s: active[s].world for s in slots_now}, images)
        except Exception as e:        # the batch as a whole failed: every route in it is an agent error
            decisions = {s: e for s in slots_now}
        for s in slots_now:
            run, d = active[s], decisions.get(s)
            if isinstance(d, Exception) or d is None:
                end(s, "agent_error", _first_line(d) if d is not None else "the driver returned no decision")
                continue
            w = run.world
            if run.video is not None:
                run.video.add(overlay(images[s], driver.camera_doc or {},
                                      d.waypoints, w.observation.command, w.ego.speed, d.target_speed,
                                      record.scale if record is not None else 4))
            w.step(d.control)
            run.path.append((w.ego.x, w.ego.y))
            reason = run.monitor.check()
            if reason is not None:
                end(s, *reason)
        if on_steps is not None:
            on_steps(len(slots_now))
