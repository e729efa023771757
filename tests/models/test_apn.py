"""Tests for models/apn.py: shapes, cumulative waypoints, batched branch selection, the loss, an overfit check."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings, strategies as st

from models.apn import APN, APNConfig, speed_l1, waypoint_l1

D = 32


def _apn(speed_head: bool = False, seed: int = 0) -> APN:
    torch.manual_seed(seed)
    return APN(APNConfig(in_dim=D, fc_sizes=(48, 32), speed_head=speed_head))


@pytest.mark.parametrize("speed_head", [False, True])
def test_apn_smoke(speed_head: bool) -> None:
    apn = _apn(speed_head)
    alpha = torch.randn(6, D, requires_grad=True)
    command = torch.tensor([0, 1, 2, 3, 0, 2])
    out = apn(alpha, command)
    assert set(out) == {"waypoints", "deltas", "branch_waypoints"} | ({"speed"} if speed_head else set())
    assert out["waypoints"].shape == (6, 2, 2) and out["deltas"].shape == (6, 2, 2)
    assert out["branch_waypoints"].shape == (6, 4, 2, 2)
    if speed_head:
        assert out["speed"].shape == (6,)
    assert all(torch.isfinite(v).all() for v in out.values())
    sum(v.square().sum() for v in out.values()).backward()
    assert alpha.grad is not None and alpha.grad.abs().sum() > 0


def test_waypoints_are_cumulative_offsets() -> None:
    apn = APN(APNConfig(in_dim=D, num_waypoints=3))
    out = apn(torch.randn(4, D), torch.tensor([0, 1, 2, 3]))
    w, d = out["waypoints"], out["deltas"]
    torch.testing.assert_close(w[:, 0], d[:, 0])  # w_1 = w_0 + Δw_1 with w_0 = (0, 0)
    torch.testing.assert_close(w[:, 1], w[:, 0] + d[:, 1])
    torch.testing.assert_close(w[:, 2], w[:, 1] + d[:, 2])


def test_batched_selection_equals_running_each_sample_through_its_branch() -> None:
    apn = _apn(speed_head=True)
    alpha = torch.randn(9, D)
    command = torch.tensor([3, 0, 2, 1, 1, 0, 3, 2, 0])
    out = apn(alpha, command)
    for i, c in enumerate(command.tolist()):
        single = apn.forward_branch(alpha[i : i + 1], c)
        for key in single:
            torch.testing.assert_close(out[key][i : i + 1], single[key], rtol=1e-5, atol=1e-6)


_APN = APN(APNConfig(in_dim=8, hidden=16, fc_sizes=(16,)))  # shared by the property test's examples


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 3), min_size=1, max_size=12), st.integers(0, 2**16))
def test_batched_selection_matches_per_branch_for_any_commands(commands: list[int], seed: int) -> None:
    alpha = torch.randn(len(commands), 8, generator=torch.Generator().manual_seed(seed))
    command = torch.tensor(commands)
    with torch.no_grad():
        out = _APN(alpha, command)["waypoints"]
        for b in set(commands):
            rows = command == b
            torch.testing.assert_close(out[rows], _APN.forward_branch(alpha[rows], b)["waypoints"],
                                       rtol=1e-5, atol=1e-6)


def test_changing_one_command_changes_only_that_sample() -> None:
    apn = _apn(speed_head=True)
    alpha = torch.randn(5, D)
    command = torch.tensor([0, 1, 2, 3, 0])
    before = apn(alpha, command)
    changed = command.clone()
    changed[2] = 3
    after = apn(alpha, changed)
    torch.testing.assert_close(after["branch_waypoints"], before["branch_waypoints"], rtol=0, atol=0)  # every branch
    for key in ("waypoints", "deltas", "speed"):
        others = [0, 1, 3, 4]
        torch.testing.assert_close(after[key][others], before[key][others], rtol=0, atol=0)
        assert not torch.allclose(after[key][2], before[key][2])


def test_branches_have_independent_weights() -> None:
    apn = _apn()
    alpha = torch.randn(1, D).expand(4, D)  # one input, every branch
    w = apn(alpha, torch.arange(4))["waypoints"]
    assert all(not torch.allclose(w[i], w[j]) for i in range(4) for j in range(i + 1, 4))


def test_apn_overfits_one_batch() -> None:
    torch.manual_seed(1)
    apn = APN(APNConfig(in_dim=D, fc_sizes=(64, 64), speed_head=True))
    alpha = torch.randn(16, D)
    command = torch.arange(16) % 4
    # targets a driver could produce: 5 m and 10 m ahead, bending with the command
    bend = torch.tensor([0.0, 0.0, 1.5, -1.5])[command] + 0.3 * alpha[:, 0]
    target = torch.stack([torch.stack([torch.full((16,), 5.0), bend], -1),
                          torch.stack([torch.full((16,), 10.0), 4 * bend], -1)], dim=1)  # (B, K, 2)
    speed = 6.0 + alpha[:, 1]
    opt = torch.optim.Adam(apn.parameters(), lr=3e-3)
    first = None
    for _ in range(400):
        opt.zero_grad()
        losses = apn.loss(apn(alpha, command), target, None, speed)
        losses["total"].backward()
        opt.step()
        first = first if first is not None else losses["waypoint"].item()
    with torch.no_grad():
        out = apn(alpha, command)
    assert first > 1.0                       # the prior starts it straight ahead; the bends are left to learn
    assert float(waypoint_l1(out["waypoints"], target)) < 0.1  # m
    assert float((out["speed"] - speed).abs().mean()) < 0.2  # m/s


def test_apn_starts_straight_ahead_at_the_waypoint_spacing() -> None:
    torch.manual_seed(0)
    alpha, command = torch.randn(64, D), torch.arange(64) % 4
    with torch.no_grad():
        prior = APN(APNConfig(in_dim=D, speed_head=True))(alpha, command)
        raw = APN(APNConfig(in_dim=D, step_prior_m=0.0))(alpha, command)
    ahead = torch.tensor([[5.0, 0.0], [10.0, 0.0]])
    assert float((prior["waypoints"] - ahead).abs().mean()) < 1.0 < float((raw["waypoints"] - ahead).abs().mean())
    assert torch.allclose(prior["deltas"].mean(dim=(0, 1)), torch.tensor([5.0, 0.0]), atol=1.0)
    with pytest.raises(ValueError, match="speed_unit_mps must be > 0"):
        APNConfig(speed_unit_mps=0.0)


def test_waypoint_l1_ignores_invalid_targets_even_if_nan() -> None:
    pred = torch.zeros(2, 2, 2, requires_grad=True)
    target = torch.tensor([[[1.0, 1.0], [float("nan"), float("nan")]], [[2.0, 0.0], [4.0, 0.0]]])
    valid = torch.tensor([[True, False], [True, True]])
    loss = waypoint_l1(pred, target, valid)
    torch.testing.assert_close(loss.detach(), torch.tensor((1 + 1 + 2 + 4) / 6))
    loss.backward()
    assert torch.isfinite(pred.grad).all() and (pred.grad[0, 1] == 0).all()
    none_valid = waypoint_l1(pred, target, torch.zeros(2, 2, dtype=torch.bool))
    assert none_valid.item() == 0.0 and none_valid.requires_grad


def test_speed_l1_ignores_absent_targets() -> None:
    pred = torch.tensor([1.0, 2.0, 3.0, 4.0], requires_grad=True)
    target = torch.tensor([2.0, float("nan"), 0.0, float("nan")])  # NaN = absent, as the loader writes it
    loss = speed_l1(pred, target)
    torch.testing.assert_close(loss.detach(), torch.tensor((1.0 + 3.0) / 2))  # the mean over the 2 present
    loss.backward()
    torch.testing.assert_close(pred.grad, torch.tensor([-0.5, 0.0, 0.5, 0.0]))  # none through the absent ones
    explicit = speed_l1(pred, torch.tensor([2.0, 2.0, 0.0, 4.0]), torch.tensor([True, False, False, True]))
    torch.testing.assert_close(explicit.detach(), torch.tensor(0.5))  # |1 − 2| and |4 − 4| over 2
    none_valid = speed_l1(pred, torch.full((4,), float("nan")))
    assert none_valid.item() == 0.0 and none_valid.requires_grad
    with pytest.raises(ValueError, match=r"speed_l1: expected pred and target of equal shape \(B,\), got \(4,\) and "
                                         r"\(4, 1\)"):
        speed_l1(pred, target[:, None])
    with pytest.raises(ValueError, match=r"speed_l1: expected valid of shape \(4,\), got \(2,\)"):
        speed_l1(pred, target, torch.ones(2, dtype=torch.bool))


def test_loss_masks_the_speed_term() -> None:
    apn = _apn(speed_head=True)
    alpha = torch.randn(4, D, requires_grad=True)
    out = apn(alpha, torch.tensor([0, 1, 2, 3]))
    speed = torch.tensor([5.0, float("nan"), float("nan"), 7.0])
    losses = apn.loss(out, torch.zeros(4, 2, 2), None, speed)
    expected = ((out["speed"][0] - 5.0).abs() + (out["speed"][3] - 7.0).abs()) / 2
    torch.testing.assert_close(losses["speed"], expected)
    torch.testing.assert_close(losses["total"], losses["waypoint"] + 0.1 * expected)
    losses["total"].backward()
    assert torch.isfinite(alpha.grad).all()
    only_first = apn.loss(out, torch.zeros(4, 2, 2), None, speed, torch.tensor([True, False, False, False]))
    torch.testing.assert_close(only_first["speed"], (out["speed"][0] - 5.0).abs())


def test_loss_requires_speed_with_speed_head() -> None:
    apn = _apn(speed_head=True)
    out = apn(torch.randn(2, D), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="speed_head=True, so a target speed"):
        apn.loss(out, torch.zeros(2, 2, 2))


@pytest.mark.parametrize(
    ("alpha_shape", "command", "message"),
    [
        ((3, D), torch.tensor([0, 1, 4]), r"command must be a branch index in 0..3, got values \[0, 1, 4\]"),
        ((3, D), torch.tensor([0, -1, 2]), r"command must be a branch index in 0..3"),
        ((3, D), torch.tensor([0.0, 1.0, 2.0]), r"expected command as integer branch indices of shape \(3,\)"),
        ((3, D), torch.tensor([0, 1]), r"expected command as integer branch indices of shape \(3,\)"),
        ((3, D + 1), torch.tensor([0, 1, 2]), rf"expected alpha of shape \(B, {D}\), got \(3, {D + 1}\)"),
    ],
)
def test_bad_inputs_are_named(alpha_shape: tuple, command: torch.Tensor, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        _apn()(torch.zeros(alpha_shape), command)


def test_config_validation_and_round_trip() -> None:
    with pytest.raises(ValueError, match="APNConfig.hidden must be a positive int, got 0"):
        APNConfig(hidden=0)
    with pytest.raises(ValueError, match="APNConfig.num_waypoints must be a positive int, got 2.5"):
        APNConfig(num_waypoints=2.5)
    with pytest.raises(ValueError, match="APNConfig.fc_sizes must be a positive int, got 0"):
        APNConfig(fc_sizes=(64, 0))
    with pytest.raises(ValueError, match="APNConfig.speed_weight must be a finite number ≥ 0, got nan"):
        APNConfig(speed_weight=float("nan"))
    cfg = APNConfig(fc_sizes=(10, 20), speed_head=True)
    assert APNConfig.from_dict(cfg.to_dict()) == cfg


def test_every_branch_is_supervised_where_it_has_a_target() -> None:
    """LBC's teacher: the loss reaches every branch with a target; the commanded row is always the frame's."""
    torch.manual_seed(0)
    apn = APN(APNConfig(in_dim=8, hidden=8, fc_sizes=(16,)))
    alpha, command = torch.randn(3, 8), torch.tensor([0, 2, 3])
    out = apn(alpha, command)
    assert out["branch_waypoints"].shape == (3, 4, 2, 2)
    assert torch.equal(out["branch_waypoints"][torch.arange(3), command], out["waypoints"])
    target, valid = torch.zeros(3, 2, 2), torch.ones(3, 2, dtype=torch.bool)
    none = apn.loss(out, target, valid, command=command, branch_waypoints=torch.full((3, 4, 2, 2), float("nan")),
                    branch_valid=torch.zeros(3, 4, 2, dtype=torch.bool))
    assert torch.allclose(none["total"], none["waypoint"])             # no branch targets: the commanded alone
    every = apn.loss(out, target, valid, command=command, branch_waypoints=torch.zeros(3, 4, 2, 2),
                     branch_valid=torch.ones(3, 4, 2, dtype=torch.bool))
    expected = out["branch_waypoints"].abs().mean()
    assert torch.allclose(every["total"], expected) and torch.allclose(every["branches"], expected)
    alpha.requires_grad_(True)
    out = apn(alpha, torch.zeros(3, dtype=torch.long))
    apn.loss(out, target, valid, command=torch.zeros(3, dtype=torch.long), branch_waypoints=torch.ones(3, 4, 2, 2),
             branch_valid=torch.ones(3, 4, 2, dtype=torch.bool))["total"].backward()
    assert all(apn.to_delta.weight.grad[b].abs().sum() > 0 for b in range(4))   # every branch learns
    only = APN(APNConfig(in_dim=8, hidden=8, fc_sizes=(16,), all_branches=False))
    terms = only.loss(only(alpha.detach(), command), target, valid, command=command,
                      branch_waypoints=torch.zeros(3, 4, 2, 2), branch_valid=torch.ones(3, 4, 2, dtype=torch.bool))
    assert "branches" not in terms                                     # the paper's: the commanded branch only


def test_the_speed_head_reads_the_measured_speed_and_weights_stops() -> None:
    """CILRS: the head knows how fast the car goes; a stop costs ``stop_weight`` times a moving frame."""
    torch.manual_seed(0)
    apn = APN(APNConfig(in_dim=8, hidden=8, fc_sizes=(16,), speed_head=True, speed_input=True, stop_weight=5.0))
    alpha, command = torch.randn(4, 8), torch.tensor([0, 1, 2, 3])
    slow, fast = apn(alpha, command, torch.zeros(4))["speed"], apn(alpha, command, torch.full((4,), 8.0))["speed"]
    assert not torch.allclose(slow, fast)                                  # the measured speed reaches the head
    with pytest.raises(ValueError, match="speed_input=True, so the measured speed"):
        apn(alpha, command)
    single = apn.forward_branch(alpha[2:3], 2, torch.full((1,), 8.0))["speed"]
    torch.testing.assert_close(single, fast[2:3], rtol=1e-5, atol=1e-6)
    pred, target = torch.tensor([1.0, 1.0]), torch.tensor([0.0, 2.0])      # a stop and a moving frame, |Δ| 1 each
    assert speed_l1(pred, target, stop_weight=5.0) == pytest.approx(1.0)   # weighted mean of equal errors
    assert speed_l1(torch.tensor([1.0, 2.0]), target, stop_weight=5.0) == pytest.approx(5 / 6)   # the stop dominates


def test_waypoint_l1_weights_samples() -> None:
    pred = torch.zeros(3, 2, 2)
    target = torch.tensor([[[1.0, 0.0], [2.0, 0.0]], [[0.0, 3.0], [0.0, 3.0]], [[float("nan"), 0.0], [5.0, 5.0]]])
    valid = torch.tensor([[True, True], [True, True], [False, True]])
    weight = torch.tensor([1.0, 2.0, 0.5])
    # Σ w·|Δ| / Σ w over the valid coordinates: (1·3 + 2·6 + 0.5·10) / (1·4 + 2·4 + 0.5·2)
    assert waypoint_l1(pred, target, valid, weight).item() == pytest.approx(20.0 / 13.0)
    assert torch.equal(waypoint_l1(pred, target, valid, torch.ones(3)), waypoint_l1(pred, target, valid))
    with pytest.raises(ValueError, match="weight of shape"):
        waypoint_l1(pred, target, valid, torch.ones(2))


def test_turning_targets_weigh_turn_weight() -> None:
    torch.manual_seed(0)
    alpha, command = torch.randn(4, D), torch.tensor([0, 2, 3, 0])
    straight = torch.tensor([[5.0, 0.0], [10.0, 0.2]])
    turn = torch.tensor([[4.5, 1.0], [7.0, 5.0]])          # far waypoint 5 m to the left: a turn
    target = torch.stack([straight, turn, straight, straight])
    plain = APN(APNConfig(in_dim=D, fc_sizes=(48, 32), all_branches=False))
    weighted = APN(APNConfig(in_dim=D, fc_sizes=(48, 32), all_branches=False, turn_weight=3.0))
    weighted.load_state_dict(plain.state_dict())
    out = plain(alpha, command)
    err = (out["waypoints"] - target).abs().sum(dim=(1, 2)).detach()        # (B,) per-sample L1 sums
    w = torch.tensor([1.0, 3.0, 1.0, 1.0])
    expected = (w * err).sum() / (w.sum() * 4)
    assert weighted.loss(out, target)["waypoint"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert torch.equal(plain.loss(out, target)["waypoint"], waypoint_l1(out["waypoints"], target))
