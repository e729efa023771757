"""TracedForward: the trace gives the eager forward's numbers to the bit, and falls back to eager where it cannot."""

from __future__ import annotations

import torch
from torch import nn

from pipelines.drive.traced import TracedForward


class _Tiny(nn.Module):
    """A network with the policy's call signature: a conv, a norm and a per-command head."""

    def __init__(self, untraceable: bool = False) -> None:
        super().__init__()
        self.conv, self.norm, self.head = nn.Conv2d(2, 4, 3, padding=1), nn.BatchNorm2d(4), nn.Linear(4, 6)
        self.untraceable = untraceable

    def forward(self, images, ego, command, speed):
        x = self.norm(self.conv(images.flatten(1, 2))).relu().mean(dim=(2, 3))            # (B, 4)
        out = self.head(x).view(-1, 3, 2) * speed[:, None, None]                           # (B, 3, 2)
        if ego is not None:
            out = out + ego.sum()
        picked = out.gather(1, command[:, None, None].expand(-1, 1, 2))[:, 0]              # (B, 2)
        result = {"waypoints": picked, "speed": speed * 2}
        if self.untraceable:
            result["note"] = "not a tensor"
        return result


def _inputs(seed: int, batch: int = 3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(batch, 2, 1, 8, 8, generator=g), torch.randint(0, 3, (batch,), generator=g),
            torch.rand(batch, generator=g))


def test_the_trace_gives_the_eager_numbers_for_new_inputs() -> None:
    net = _Tiny().eval()
    forward = TracedForward(net)
    with torch.inference_mode():
        for seed in range(4):
            images, command, speed = _inputs(seed)
            got, want = forward(images, None, command, speed), net(images, None, command, speed)
            assert got.keys() == want.keys()
            assert all(torch.equal(got[k], want[k]) for k in want)
    assert forward._trace not in (None, False)                     # it did trace
    assert all(p.requires_grad for p in net.parameters())          # and left the weights as they were


def test_other_shapes_and_an_ego_run_eagerly() -> None:
    net = _Tiny().eval()
    forward = TracedForward(net)
    with torch.inference_mode():
        forward(*_inputs(0)[:1], None, *_inputs(0)[1:])
        images, command, speed = _inputs(1, batch=5)                # another batch size than the traced one
        got, want = forward(images, None, command, speed), net(images, None, command, speed)
        assert torch.equal(got["waypoints"], want["waypoints"])
        ego = torch.ones(5, 2, 6)
        got, want = forward(images, ego, command, speed), net(images, ego, command, speed)
        assert torch.equal(got["waypoints"], want["waypoints"])


def test_a_network_that_does_not_trace_runs_eagerly() -> None:
    net = _Tiny(untraceable=True).eval()
    forward = TracedForward(net)
    with torch.inference_mode():
        for seed in range(2):
            images, command, speed = _inputs(seed)
            assert forward(images, None, command, speed)["note"] == "not a tensor"
    assert forward._trace is False
