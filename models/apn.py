"""The Action Prediction Network: four command branches, each FC → h0 → GRU predicting K waypoint offsets."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from models._config import check_non_negative, check_positive_int, dataclass_from_dict

__all__ = ["APNConfig", "APN", "waypoint_l1", "speed_l1", "STOP_MPS", "SPEED_SCALE_MPS"]

STOP_MPS = 0.5         # m/s: a target speed below this is a stop (the PID brakes below 0.4)
SPEED_SCALE_MPS = 10.0  # m/s: the measured speed enters the speed head divided by this

# Shape legend: B batch, D latent width (α_t), N branches, H GRU hidden, K waypoints.
# Branch order (paper; datakit.schema.BRANCHES): 0 follow lane, 1 straight, 2 left, 3 right.


@dataclass
class APNConfig:
    """Shape of the APN (paper, "Action Prediction"); waypoints are in the ego frame, x forward, y left, m."""

    in_dim: int = 128  # D, width of α_t
    hidden: int = 64  # H, GRU hidden size; the branch FC layers end in h0 of this width
    num_branches: int = 4  # N: follow lane, straight, left, right
    num_waypoints: int = 2  # K: w_near (5 m) and w_far (10 m)
    fc_sizes: tuple[int, ...] = (256, 128)  # hidden FC widths of each branch before h0 (ReLU between)
    speed_head: bool = False  # add a per-branch target-speed output (m/s) for the controller
    speed_weight: float = 0.1  # weight of the speed L1 term in APN.loss (only with speed_head)
    all_branches: bool = True  # supervise every branch with its own manoeuvre's waypoints where the data has them
    #                            (LBC's teacher); False: only the commanded branch, as the paper
    speed_input: bool = False  # the speed head also reads the measured speed (CILRS): it knows how fast the car goes
    stop_weight: float = 1.0   # weight of the speed L1 on frames whose target is a stop (< STOP_MPS): a head that
    #                            sees few of them learns to keep driving
    step_prior_m: float = 5.0  # each GRU step predicts Δw_i − (step_prior_m, 0): the network starts at "straight
    #                            ahead at the waypoints' spacing" instead of at the origin (0: the raw offset)
    speed_unit_mps: float = SPEED_SCALE_MPS  # the speed head's output is in this unit (its input's: measured / 10)

    def __post_init__(self) -> None:
        for name in ("in_dim", "hidden", "num_branches", "num_waypoints"):
            check_positive_int("APNConfig", name, getattr(self, name))
        self.fc_sizes = tuple(self.fc_sizes)  # lists come back from config.json
        for width in self.fc_sizes:
            check_positive_int("APNConfig", "fc_sizes", width)
        check_non_negative("APNConfig", "speed_weight", self.speed_weight)
        check_non_negative("APNConfig", "stop_weight", self.stop_weight)
        check_non_negative("APNConfig", "step_prior_m", self.step_prior_m)
        if not self.speed_unit_mps > 0:
            raise ValueError(f"APNConfig: speed_unit_mps must be > 0, got {self.speed_unit_mps!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict for config.json."""
        d = asdict(self)
        d["fc_sizes"] = list(self.fc_sizes)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "APNConfig":
        """Inverse of `to_dict`; unknown keys raise ValueError naming them."""
        return dataclass_from_dict(cls, d)


# ---- helpers -----------------------------------------------------------------------------------


def waypoint_l1(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mean L1 error over the valid waypoints (both coordinates), m.

    Args:
        pred: (B, K, 2) predicted waypoints.
        target: (B, K, 2) target waypoints.
        valid: (B, K) bool, False where the target does not exist (e.g. the episode ends before 10 m);
            None = all valid.

    Returns:
        A scalar; 0 (still attached to the graph) when no waypoint is valid.

    Raises:
        ValueError: the shapes disagree.
    """
    if pred.shape != target.shape or pred.ndim != 3 or pred.shape[-1] != 2:
        raise ValueError(f"waypoint_l1: expected pred and target of equal shape (B, K, 2), got "
                         f"{tuple(pred.shape)} and {tuple(target.shape)}")
    if valid is None:
        return (pred - target).abs().mean()
    if tuple(valid.shape) != tuple(pred.shape[:2]):
        raise ValueError(f"waypoint_l1: expected valid of shape {tuple(pred.shape[:2])}, got {tuple(valid.shape)}")
    mask = valid.to(pred.dtype).unsqueeze(-1)  # (B, K, 1)
    # masked targets may hold NaN placeholders: select, don't multiply, so NaN never reaches the sum
    err = torch.where(mask.bool(), (pred - target).abs(), torch.zeros_like(pred))  # (B, K, 2)
    return err.sum() / (mask.sum() * 2).clamp(min=1.0)


def speed_l1(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None,
             stop_weight: float = 1.0) -> torch.Tensor:
    """Mean L1 error over the samples whose target speed exists, m/s; stops (target < ``STOP_MPS``) weighted.

    Args:
        pred: (B,) predicted target speeds.
        target: (B,) target speeds; NaN where absent (the loader's fill value).
        valid: (B,) bool, False where the target does not exist; None = wherever the target is finite.
        stop_weight: weight of a sample whose target is a stop (the weighted mean: Σ w·|Δ| / Σ w).

    Returns:
        A scalar; 0 (still attached to the graph) when no target is valid.

    Raises:
        ValueError: the shapes disagree.
    """
    if pred.ndim != 1 or pred.shape != target.shape:
        raise ValueError(f"speed_l1: expected pred and target of equal shape (B,), got "
                         f"{tuple(pred.shape)} and {tuple(target.shape)}")
    if valid is None:
        valid = torch.isfinite(target)
    elif tuple(valid.shape) != tuple(pred.shape):
        raise ValueError(f"speed_l1: expected valid of shape {tuple(pred.shape)}, got {tuple(valid.shape)}")
    valid = valid.bool()
    # select, don't multiply: a NaN target must reach neither the sum nor the gradient
    target = torch.where(valid, target, pred.detach())  # (B,) absent targets replaced by the prediction
    weight = torch.where(valid, torch.where(target < STOP_MPS, stop_weight, 1.0), 0.0).to(pred.dtype)   # (B,)
    err = torch.where(valid, (pred - target).abs(), torch.zeros_like(pred)) * weight  # (B,)
    return err.sum() / weight.sum().clamp(min=1e-12 if stop_weight > 0 else 1.0)


# ---- blocks ------------------------------------------------------------------------------------


class _BranchLinear(nn.Module):
    """N independent linear layers applied in one batched matmul: (B, I) or (N, B, I) → (N, B, O)."""

    def __init__(self, num_branches: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_branches, in_features, out_features))  # (N, I, O)
        self.bias = nn.Parameter(torch.empty(num_branches, 1, out_features))  # (N, 1, O)
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default init, per branch
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim == 2:  # the same input for every branch
            return torch.einsum("bi,nio->nbo", x, self.weight) + self.bias  # (N, B, O)
        return torch.baddbmm(self.bias, x, self.weight)  # (N, B, I) @ (N, I, O) -> (N, B, O)

    def select(self, branch: int, x: torch.Tensor) -> torch.Tensor:
        """One branch only: (B, I) → (B, O)."""
        return torch.addmm(self.bias[branch], x, self.weight[branch])


class _BranchGRUCell(nn.Module):
    """N GRU cells (torch.nn.GRUCell's equations), all branches in one batched matmul per gate group."""

    def __init__(self, num_branches: int, input_size: int, hidden_size: int) -> None:
        super().__init__()
        self.hidden_size = hidden_size
        self.input_gates = _BranchLinear(num_branches, input_size, 3 * hidden_size)  # W_i{r,z,n}
        self.hidden_gates = _BranchLinear(num_branches, hidden_size, 3 * hidden_size)  # W_h{r,z,n}
        bound = 1.0 / math.sqrt(hidden_size)  # GRUCell's default init
        for p in self.parameters():
            nn.init.uniform_(p, -bound, bound)

    @staticmethod
    def _cell(gi: torch.Tensor, gh: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        i_r, i_z, i_n = gi.chunk(3, dim=-1)  # (..., H) each
        h_r, h_z, h_n = gh.chunk(3, dim=-1)
        r = torch.sigmoid(i_r + h_r)
        z = torch.sigmoid(i_z + h_z)
        n = torch.tanh(i_n + r * h_n)
        return (1 - z) * n + z * h

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return self._cell(self.input_gates(x), self.hidden_gates(h), h)  # (N, B, H)

    def select(self, branch: int, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return self._cell(self.input_gates.select(branch, x), self.hidden_gates.select(branch, h), h)  # (B, H)


# ---- network -----------------------------------------------------------------------------------


class APN(nn.Module):
    """α_t + command → K waypoints, as cumulative offsets predicted by the command's branch.

    Every branch runs on the whole batch in one batched op and the command's branch is gathered per
    sample, so the cost does not depend on the mix of commands and there is no Python loop over samples.
    """

    def __init__(self, cfg: APNConfig) -> None:
        super().__init__()
        self.cfg = cfg
        n, widths = cfg.num_branches, (cfg.in_dim, *cfg.fc_sizes)
        self.fc = nn.ModuleList(_BranchLinear(n, a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.to_h0 = _BranchLinear(n, widths[-1], cfg.hidden)
        self.gru = _BranchGRUCell(n, 2, cfg.hidden)  # input: the previous waypoint (x, y)
        self.to_delta = _BranchLinear(n, cfg.hidden, 2)  # output: Δw_i − prior (x, y), m
        self.to_speed = _BranchLinear(n, widths[-1] + int(cfg.speed_input), 1) if cfg.speed_head else None
        self.register_buffer("prior", torch.tensor([cfg.step_prior_m, 0.0]), persistent=False)  # (2,)

    def _delta(self, h: torch.Tensor, branch: int | None = None) -> torch.Tensor:
        """Δw_i of the GRU state h: (N, B, H) → (N, B, 2), or one branch's (B, H) → (B, 2)."""
        out = self.to_delta(h) if branch is None else self.to_delta.select(branch, h)
        return out + self.prior.to(out.dtype)

    def _speed(self, x: torch.Tensor, speed: torch.Tensor | None, branch: int | None = None) -> torch.Tensor:
        """Target speed (m/s) of the branch features: (N, B, F) → (N, B, 1), or one branch's (B, F) → (B, 1)."""
        assert self.to_speed is not None
        f = self._speed_features(x, speed)
        out = self.to_speed(f) if branch is None else self.to_speed.select(branch, f)
        return out * self.cfg.speed_unit_mps

    def _check(self, alpha: torch.Tensor, command: torch.Tensor) -> None:
        if alpha.ndim != 2 or alpha.shape[1] != self.cfg.in_dim:
            raise ValueError(f"APN: expected alpha of shape (B, {self.cfg.in_dim}), got {tuple(alpha.shape)}")
        if command.shape != alpha.shape[:1] or command.dtype.is_floating_point or command.dtype == torch.bool:
            raise ValueError(f"APN: expected command as integer branch indices of shape ({alpha.shape[0]},), "
                             f"got {command.dtype} {tuple(command.shape)}")
        if command.numel() and (int(command.min()) < 0 or int(command.max()) >= self.cfg.num_branches):
            raise ValueError(f"APN: command must be a branch index in 0..{self.cfg.num_branches - 1}, "
                             f"got values {sorted(set(command.tolist()))}")

    def _speed_features(self, x: torch.Tensor, speed: torch.Tensor | None) -> torch.Tensor:
        """The speed head's input: the branch features, and with ``speed_input`` the measured speed / 10 m/s."""
        if not self.cfg.speed_input:
            return x
        if speed is None:
            raise ValueError("APN: the config has speed_input=True, so the measured speed (B,) is required")
        v = (speed.to(x.dtype) / SPEED_SCALE_MPS).nan_to_num(0.0)          # (B,)
        v = v.expand(*x.shape[:-1]) if x.ndim == 3 else v                   # (N, B) or (B,)
        return torch.cat([x, v.unsqueeze(-1)], dim=-1)                      # (..., F + 1)

    def forward(self, alpha: torch.Tensor, command: torch.Tensor,
                speed: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Predict the waypoints of each sample's command branch.

        Args:
            alpha: (B, D) merged embedding α_t.
            command: (B,) integer branch index, 0 follow lane, 1 straight, 2 left, 3 right.
            speed: (B,) the measured speed, m/s (the speed head's input with ``speed_input``).

        Returns:
            ``waypoints`` (B, K, 2) w_1..w_K in the ego frame (m), ``deltas`` (B, K, 2) the offsets
            Δw_i = w_i − w_{i−1} (w_0 = (0, 0)), ``branch_waypoints`` (B, N, K, 2) every branch's waypoints,
            and ``speed`` (B,) target speed (m/s) with ``speed_head``.

        Raises:
            ValueError: wrong shapes, or a command outside 0..N−1.
        """
        self._check(alpha, command)
        b = alpha.shape[0]
        x = alpha
        for layer in self.fc:
            x = torch.relu(layer(x))  # (N, B, F)
        h = torch.tanh(self.to_h0(x))  # h0 in the GRU state's range (−1, 1): (N, B, H)
        w = alpha.new_zeros(self.cfg.num_branches, b, 2)  # w_0 = (0, 0), (N, B, 2)
        steps = []
        for _ in range(self.cfg.num_waypoints):  # K steps of the GRU, not a loop over samples
            h = self.gru(w, h)  # (N, B, H)
            delta = self._delta(h)  # (N, B, 2)
            w = w + delta
            steps.append(delta)
        all_deltas = torch.stack(steps, dim=2)  # (N, B, K, 2)
        rows = torch.arange(b, device=alpha.device)
        deltas = all_deltas[command, rows]  # gather each sample's branch: (B, K, 2)
        out = {"waypoints": deltas.cumsum(dim=1), "deltas": deltas,  # (B, K, 2) each
               "branch_waypoints": all_deltas.cumsum(dim=2).transpose(0, 1)}  # (N, B, K, 2) -> (B, N, K, 2)
        if self.to_speed is not None:
            out["speed"] = self._speed(x, speed)[command, rows, 0]  # (N, B, 1) -> (B,)
        return out

    def forward_branch(self, alpha: torch.Tensor, branch: int,
                       speed: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Run one branch on every sample, e.g. to compare what each command would do for one input.

        Args:
            alpha: (B, D) merged embedding α_t.
            branch: the branch index, 0..N−1.
            speed: (B,) the measured speed (with ``speed_input``).

        Returns:
            The same keys and shapes as :meth:`forward`.
        """
        if not 0 <= int(branch) < self.cfg.num_branches:
            raise ValueError(f"APN.forward_branch: branch must be in 0..{self.cfg.num_branches - 1}, got {branch}")
        x = alpha
        for layer in self.fc:
            x = torch.relu(layer.select(branch, x))  # (B, F)
        h = torch.tanh(self.to_h0.select(branch, x))  # (B, H)
        w = alpha.new_zeros(alpha.shape[0], 2)  # (B, 2)
        steps = []
        for _ in range(self.cfg.num_waypoints):
            h = self.gru.select(branch, w, h)  # (B, H)
            delta = self._delta(h, branch)  # (B, 2)
            w = w + delta
            steps.append(delta)
        stacked = torch.stack(steps, dim=1)  # (B, K, 2)
        out = {"waypoints": stacked.cumsum(dim=1), "deltas": stacked}
        if self.to_speed is not None:
            out["speed"] = self._speed(x, speed, branch)[:, 0]  # (B,)
        return out

    def loss(
        self,
        out: dict[str, torch.Tensor],
        waypoints: torch.Tensor,
        valid: torch.Tensor | None = None,
        speed: torch.Tensor | None = None,
        speed_valid: torch.Tensor | None = None,
        command: torch.Tensor | None = None,
        branch_waypoints: torch.Tensor | None = None,
        branch_valid: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Combine the heads by name: L1 on valid waypoints + ``speed_weight`` × L1 on valid speeds.

        With ``all_branches`` and the targets of every branch (``branch_waypoints``, ``branch_valid``,
        ``command``), the waypoint term of ``total`` is the L1 over every valid waypoint of every branch
        (the commanded branch's row always holds ``waypoints``/``valid``, so a sample without branch
        targets counts its commanded branch alone); ``waypoint`` stays the commanded branch's L1.

        Args:
            out: the dict returned by :meth:`forward`.
            waypoints: (B, K, 2) target waypoints of the commanded branch (m).
            valid: (B, K) bool validity mask of the waypoint targets; None = all valid.
            speed: (B,) target speed (m/s), NaN where absent; required when the config has ``speed_head``.
            speed_valid: (B,) bool validity mask of the speed targets; None = wherever ``speed`` is finite.
            command: (B,) the commanded branch of each sample (with ``branch_waypoints``).
            branch_waypoints: (B, N, K, 2) every branch's target waypoints (NaN where absent).
            branch_valid: (B, N, K) bool.

        Returns:
            ``total``, ``waypoint`` and, with the speed head, ``speed`` (unweighted); ``branches`` (the L1
            over every branch) when every branch is supervised; scalars.

        Raises:
            ValueError: ``speed_head`` is on and ``speed`` is missing, or a shape disagrees.
        """
        terms = {"waypoint": waypoint_l1(out["waypoints"], waypoints, valid)}
        total = terms["waypoint"]
        if self.cfg.all_branches and branch_waypoints is not None and branch_valid is not None \
                and command is not None:
            b, n = branch_waypoints.shape[:2]
            rows = torch.arange(b, device=waypoints.device)
            target = branch_waypoints.clone()                                     # (B, N, K, 2)
            mask = branch_valid.bool().clone()                                   # (B, N, K)
            target[rows, command] = waypoints
            mask[rows, command] = torch.ones_like(mask[:, 0]) if valid is None else valid.bool()
            pred = out["branch_waypoints"]                                       # (B, N, K, 2)
            terms["branches"] = waypoint_l1(pred.reshape(b * n, *pred.shape[2:]),
                                            target.reshape(b * n, *target.shape[2:]),
                                            mask.reshape(b * n, mask.shape[2]))
            total = terms["branches"]
        if self.to_speed is not None:
            if speed is None:
                raise ValueError("APN.loss: the config has speed_head=True, so a target speed (B,) is required")
            terms["speed"] = speed_l1(out["speed"], speed, speed_valid, self.cfg.stop_weight)
            total = total + self.cfg.speed_weight * terms["speed"]
        return {"total": total, **terms}
