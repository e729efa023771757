"""Pinned bytes: a rendered frame sequence and the world's records of it, against digests of the code before the
closed-loop speed-up (the perf brief: "every output byte unchanged").

The sequence exercises what the renderer and the world draw on: traffic and pedestrians around the ego, lights
changing, junctions, the static selection moving with the ego, and a close pass by a building (near-plane
clipping), in the synth's four cameras with segmentation and the closed loop's front camera. The controls are
scripted here (no autopilot, no PID), so only the world and the renderer can move these bytes. A change meant to
move them (new geometry, other traffic rules) recomputes the digests: the assertion message prints them.
"""

from __future__ import annotations

import hashlib
import json
import math

from datakit.synth import TRAIN_WEATHERS, Control, EvalScenarioConfig, Renderer, World, default_cameras, eval_scenarios

FRAMES = 150
# sha256 of every image (name, then the raw array bytes) and of every measurement record (sorted-key JSON)
PINNED = {"images": "83df5924d3baeca2be78023acfe2d067b2b3bf97241f54a440b2e3db4f8adb6f",
          "records": "bee13caeac81b9703934d8b84912f757476a6fdccb2d44b40e75c09729420ac8"}


def follow(world: World, speed: float = 6.0) -> Control:
    """A pure-pursuit driver on the route's lane centre: aims 6 m ahead, keeps ``speed`` m/s."""
    e, (x, y) = world.ego, world.observation.route[3]
    c, s = math.cos(e.yaw), math.sin(e.yaw)
    dx, dy = x - e.x, y - e.y
    err = math.atan2(-dx * s + dy * c, dx * c + dy * s)                  # rad, left +
    steer = max(-1.0, min(1.0, -1.5 * err))                               # CARLA's sign: right +
    return Control(steer, 0.6 if e.speed < speed else 0.0, 0.3 if e.speed > speed + 1.0 else 0.0)


def scripted(world: World) -> Control:
    """The route for 110 frames, then a hard left across the kerb towards the buildings."""
    return follow(world) if world.frame < 110 else Control(-0.8, 0.5, 0.0)


def sequence_digests() -> dict[str, str]:
    sc = eval_scenarios(EvalScenarioConfig(routes=1, seed=3, route_length_m=200.0, vehicles=8, pedestrians=8))[0]
    world = sc.world()
    renderers = [Renderer(world.town, default_cameras(48), TRAIN_WEATHERS[3]), sc.renderer(64)]
    images, records = hashlib.sha256(), hashlib.sha256()
    for _ in range(FRAMES):
        for renderer in renderers:
            for name, image in sorted(renderer.render(world).items()):
                images.update(name.encode())
                images.update(image.tobytes())
        records.update(json.dumps(world.observation.to_measurement(), sort_keys=True).encode())
        world.step(scripted(world))
    records.update(json.dumps([e.to_dict() for e in world.event_log], sort_keys=True).encode())
    return {"images": images.hexdigest(), "records": records.hexdigest()}


def test_rendered_frames_and_records_are_pinned() -> None:
    got = sequence_digests()
    assert got == PINNED, f"the rendered frames or the world's records moved: {got}"
