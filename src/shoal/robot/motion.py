"""Motion models (docs/robot.md): a command -> a change of pose over one decision step dt.

Each model is one batched function over poses [..., N, 3] = (x m, y m, psi rad), with the
per-robot limits of :class:`shoal.robot.spec.Limits` broadcast over the last batch dim N.
Every model satisfies :class:`MotionModel`, the one protocol callers use (nobody compares
model names), and declares two action encodings used everywhere in the project:

* continuous: actions in [-1, 1]^2, mapped linearly onto the model's command box;
* discrete: an integer index into the model's grid of commands.

Out-of-range continuous actions are clamped to [-1, 1] and discrete indices to the grid; the
models never produce a motion outside their limits, whatever the action.
:func:`build_model` turns a scenario's fields into its model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

import torch

from shoal.robot.dynamics import (
    B_RANGE_DEG,
    F_RANGE_HZ,
    ForwardModel,
    default_forward_model,
    same_or_broadcast,
)
from shoal.robot.spec import PROTOTYPE, Limits

# The data-driven model's command grid (P2's table): f in Hz, b in degrees.
F_GRID_HZ = (0.5, 0.8, 1.0, 1.2)
B_GRID_DEG = (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0)

INVERSE_WEIGHTS = (1.0 / 0.35, 1.0 / 1.2)  # (s/m, s/rad): the metric of "closest achievable"

MODEL_NAMES = ("datadriven", "tailbeat", "tracked")


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap angles (rad) [...] to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def unicycle(
    pose: torch.Tensor, v: torch.Tensor, omega: torch.Tensor, dt: torch.Tensor | float
) -> torch.Tensor:
    """The data-driven model's integration of (v m/s, omega rad/s) [..., N] over dt s
    (a float or [..., N]) from pose [..., N, 3], with the midpoint heading::

        psi' = psi + omega dt,  p' = p + v dt [cos(psi + omega dt / 2), sin(psi + omega dt / 2)]
    """
    heading = pose[..., 2] + 0.5 * omega * dt
    x = pose[..., 0] + v * dt * torch.cos(heading)
    y = pose[..., 1] + v * dt * torch.sin(heading)
    psi = wrap_angle(pose[..., 2] + omega * dt)
    return torch.stack([x, y, psi], dim=-1)


def lagged_unicycle(
    pose: torch.Tensor,
    v0: torch.Tensor,
    w0: torch.Tensor,
    v: torch.Tensor,
    w: torch.Tensor,
    lag: torch.Tensor | float,
    t: torch.Tensor | float,
    substeps: int = 8,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Motion whose velocities settle from (v0, w0) to the commanded (v, w) (m/s, rad/s,
    [..., N]) with a first-order lag of time constant ``lag`` (s, a float or [..., N]; 0 is
    no lag), over ``t`` s (a float or [..., N]) from pose [..., N, 3]::

        v(s) = v + (v0 - v) e^(-s / lag),  psi(s) = psi + w s + (w0 - w) lag (1 - e^(-s / lag))

    The heading in closed form, the position by ``substeps`` midpoint sub-steps. Returns the
    poses [..., N, 3] and the velocities reached, v(t) and w(t) [..., N]. A real fish settles
    into a new command over a fraction of a second (docs/environment.md, "Command lag and
    domain randomisation"); with lag 0 this is
    :func:`unicycle` up to the sub-steps' rounding.
    """
    t = torch.as_tensor(t, dtype=v.dtype, device=v.device).expand_as(v)
    L = torch.as_tensor(lag, dtype=v.dtype, device=v.device).expand_as(v).clamp(min=1e-6)
    k = substeps
    s = t[..., None] * ((torch.arange(k, dtype=v.dtype, device=v.device) + 0.5) / k)
    decay = torch.exp(-s / L[..., None])  # [..., N, k]
    vs = v[..., None] + (v0 - v)[..., None] * decay
    psi = pose[..., 2:3] + w[..., None] * s + ((w0 - w) * L)[..., None] * (1 - decay)
    h = t[..., None] / k
    x = pose[..., 0] + (vs * torch.cos(psi) * h).sum(-1)
    y = pose[..., 1] + (vs * torch.sin(psi) * h).sum(-1)
    d = torch.exp(-t / L)
    heading = wrap_angle(pose[..., 2] + w * t + (w0 - w) * L * (1 - d))
    return torch.stack([x, y, heading], dim=-1), v + (v0 - v) * d, w + (w0 - w) * d


class MotionModel(Protocol):
    """What every caller of a motion model may use; both models below satisfy it.

    Shapes: poses [..., N, 3] (m, m, rad); continuous actions [..., N, action_dim] in [-1, 1];
    discrete actions [..., N] long grid indices in [0, n_discrete); ``limits`` per robot [N].
    """

    name: ClassVar[str]  # "datadriven", "tailbeat" or "tracked", for records and messages
    # what an action means: "cpg" (f, b) commands, or "waypoint" (turn, step) ones; a
    # policy plays only models of its own encoding
    action_encoding: ClassVar[str]
    action_dim: ClassVar[int]  # size of a continuous action
    n_discrete: ClassVar[int]  # size of the command grid
    fast_indices: ClassVar[tuple[int, ...]]  # grid indices at top speed, one per steering
    dt: float  # decision period, s

    def step(
        self,
        pose: torch.Tensor,
        action: torch.Tensor,
        limits: Limits,
        generator: torch.Generator | None = None,
        noise: bool = True,
    ) -> torch.Tensor:
        """pose [..., N, 3], action (continuous or discrete) -> next pose [..., N, 3]."""
        ...

    def grid_action(self, index: torch.Tensor, discrete: bool) -> torch.Tensor:
        """Grid index [...] -> the env action for that grid point (index or [..., 2])."""
        ...

    def velocity_to_action(
        self, v: torch.Tensor, omega: torch.Tensor, limits: Limits, discrete: bool = False
    ) -> torch.Tensor:
        """Requested (v m/s, omega rad/s) [..., N] -> the closest action of this model."""
        ...

    def max_step_length(self, limits: Limits) -> torch.Tensor:
        """Largest displacement of one step, [N] m."""
        ...

    def max_step_length_nominal(self) -> float:
        """Largest noise-free step of a robot with speed factor 1, m."""
        ...

    def hold_index(self) -> int:
        """Grid index a robot plays to stay put (a fish cannot stop: the slowest, tightest)."""
        ...

    def cpg_command(
        self, action: torch.Tensor, limits: Limits | None = None, discrete: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Action [..., 2] or [...] -> (f Hz, bias rad) [...] float64 a CPG plays for it."""
        ...


class ModelSettings(Protocol):
    """The fields :func:`build_model` reads; a scenario's ``robots`` record
    (:class:`shoal.config.RobotsConfig`) has them."""

    @property
    def model(self) -> str:
        """The motion model's name, one of :data:`MODEL_NAMES`."""

    @property
    def sigma_v(self) -> float:
        """The data-driven model's speed noise (std), m/s."""

    @property
    def sigma_omega(self) -> float:
        """The data-driven model's yaw-rate noise (std), rad/s."""

    @property
    def dynamics_weights(self) -> str | None:
        """Path of fitted F_s weights; None uses the shipped ones."""


@dataclass(frozen=True)
class ModelChoice:
    """:class:`ModelSettings` for a caller without a scenario (e.g. a recorded trajectory,
    which keeps only the model's name): noise-free, with the shipped F_s."""

    model: str
    sigma_v: float = 0.0
    sigma_omega: float = 0.0
    dynamics_weights: str | None = None


# --------------------------------------------------------------------------------------------
# Tail-beat kinematics (P1)
# --------------------------------------------------------------------------------------------


@dataclass
class TailBeatModel:
    """P1's tail-beat kinematics (docs/robot.md), one step = one decision period dt.

    Native action (dpsi rad, dd m) with |dpsi| <= min(pi/4, omega_max*dt) and
    dd in [dd_min, v_max*dt*speed_factor] (the team's speed factor scales the top speed)::

        psi' = psi + dpsi
        p'   = p + dd * [cos(psi'), sin(psi')]

    Continuous actions a in [-1, 1]^2: dpsi = a0 * bound, dd = dd_min + (a1+1)/2 (dd_max-dd_min).
    Discrete: a 5 x 3 grid, index k = 3*i + j, dpsi in {-1, -1/2, 0, 1/2, 1} * bound and
    dd in {dd_min, midpoint, v_max*dt}.
    """

    dt: float = 1.0
    v_max: float = PROTOTYPE.max_speed
    forward: ForwardModel | None = None  # the F_s its commands are inverted through (shipped)
    _executor: TrackedTailBeatModel | None = field(
        default=None, init=False, repr=False, compare=False
    )
    name: ClassVar[str] = "tailbeat"
    action_encoding: ClassVar[str] = "waypoint"
    n_discrete: ClassVar[int] = 15
    action_dim: ClassVar[int] = 2
    fast_indices: ClassVar[tuple[int, ...]] = (2, 5, 8, 11, 14)  # full length, every turn

    def max_step_length_nominal(self) -> float:
        """Largest step of a robot with speed factor 1, m."""
        return self.v_max * self.dt

    def bounds(self, limits: Limits) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-robot (dpsi bound rad, dd_min m, dd_max m), each [N]."""
        dpsi_max = torch.clamp(limits.omega_max * self.dt, max=math.pi / 4)
        dd_max = self.v_max * self.dt * limits.speed_factor
        dd_min = torch.minimum(limits.dd_min, dd_max)
        return dpsi_max, dd_min, dd_max

    def discrete_to_continuous(self, index: torch.Tensor) -> torch.Tensor:
        """Grid index [...] (long) -> continuous action [..., 2] in [-1, 1]."""
        k = index.long().clamp(0, self.n_discrete - 1)
        i, j = k // 3, k % 3
        return torch.stack([i.float() / 2 - 1, j.float() - 1], dim=-1)

    def native(self, action: torch.Tensor, limits: Limits) -> tuple[torch.Tensor, torch.Tensor]:
        """Continuous action [..., N, 2] -> (dpsi rad, dd m), each [..., N]."""
        a = action.clamp(-1.0, 1.0)
        dpsi_max, dd_min, dd_max = self.bounds(limits)
        dpsi = a[..., 0] * dpsi_max
        dd = dd_min + 0.5 * (a[..., 1] + 1.0) * (dd_max - dd_min)
        return dpsi, dd

    def step(
        self,
        pose: torch.Tensor,
        action: torch.Tensor,
        limits: Limits,
        generator: torch.Generator | None = None,
        noise: bool = True,
    ) -> torch.Tensor:
        """pose [..., N, 3], action [..., N, 2] (continuous) or [..., N] (discrete index).

        The kinematics are deterministic; ``generator`` and ``noise`` exist for a uniform call.
        """
        if not action.is_floating_point():
            action = self.discrete_to_continuous(action)
        dpsi, dd = self.native(action, limits)
        psi = wrap_angle(pose[..., 2] + dpsi)
        x = pose[..., 0] + dd * torch.cos(psi)
        y = pose[..., 1] + dd * torch.sin(psi)
        return torch.stack([x, y, psi], dim=-1)

    def velocity_to_action(
        self, v: torch.Tensor, omega: torch.Tensor, limits: Limits, discrete: bool = False
    ) -> torch.Tensor:
        """Requested (v m/s, omega rad/s) [..., N] -> the closest action of this model."""
        dpsi_max, dd_min, dd_max = self.bounds(limits)
        a0 = (omega * self.dt / dpsi_max).clamp(-1, 1)
        a1 = (2 * (v * self.dt - dd_min) / (dd_max - dd_min) - 1).clamp(-1, 1)
        cont = torch.stack([a0, a1], dim=-1)
        if not discrete:
            return cont
        i = torch.round((a0 + 1) * 2).long()
        j = torch.round(a1 + 1).long()
        return 3 * i + j

    def max_step_length(self, limits: Limits) -> torch.Tensor:
        """Largest displacement of one step, [N] m."""
        return self.bounds(limits)[2]

    def grid_action(self, index: torch.Tensor, discrete: bool) -> torch.Tensor:
        """Grid index [...] -> the env action for that grid point (index or [..., 2])."""
        return index.long() if discrete else self.discrete_to_continuous(index)

    def hold_index(self) -> int:
        """The tightest left turn at the shortest step: i = 4 (dpsi = +bound), j = 0 (dd_min)."""
        return 3 * 4 + 0

    def cpg_command(
        self, action: torch.Tensor, limits: Limits | None = None, discrete: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Tail-beat action [..., N, 2] (continuous) or [..., N] (grid index) -> (f Hz, bias
        rad) [..., N] float64: the CPG command that makes a fish of the shipped F_s swim the
        action's waypoint, through the one-decision tracker and the inverse of F_s
        (:class:`TrackedTailBeatModel`, P1's way of driving its waypoints). ``limits`` are
        required (the waypoint's bounds and the inverse are per robot)."""
        if self._executor is None:
            self._executor = TrackedTailBeatModel(
                dt=self.dt, sigma_v=0.0, sigma_omega=0.0, forward=self.forward
            )
        return self._executor.cpg_command(action, limits, discrete)


# --------------------------------------------------------------------------------------------
# Data-driven CPG model (P2)
# --------------------------------------------------------------------------------------------

_INVERSE_CACHES: dict[int, dict] = {}  # id(ForwardModel) -> its grids and inverse table


@dataclass
class DataDrivenModel:
    """P2's data-driven CPG model (docs/robot.md): F_s(f, b) -> (v, omega), unicycle over dt.

    v and omega are scaled by the robot's speed and yaw factors, then perturbed by Gaussian
    noise (sigma_v m/s, sigma_omega rad/s) drawn from the caller's generator, and the pose
    integrates with the midpoint heading::

        psi' = psi + omega*dt,  p' = p + v*dt*[cos(psi + omega*dt/2), sin(psi + omega*dt/2)]

    Continuous actions a in [-1, 1]^2 map to f = 0.85 + 0.35*a0 Hz and b = 30*a1 deg.
    Discrete: index k = 7*i + j over f = F_GRID_HZ[i], b = B_GRID_DEG[j] (28 points).
    """

    dt: float = 0.5
    sigma_v: float = 0.02
    sigma_omega: float = 0.05
    forward: ForwardModel | None = None
    name: ClassVar[str] = "datadriven"
    action_encoding: ClassVar[str] = "cpg"
    n_discrete: ClassVar[int] = 28
    action_dim: ClassVar[int] = 2
    fast_indices: ClassVar[tuple[int, ...]] = (14, 15, 16, 17, 18, 19, 20)  # 1.0 Hz, every b

    def max_step_length_nominal(self) -> float:
        """Largest noise-free step of a robot with speed factor 1, m."""
        return float(self._grid_vw[:, 0].max()) * self.dt

    def __post_init__(self) -> None:
        if self.forward is None:
            self.forward = default_forward_model()
        f = torch.tensor(F_GRID_HZ).repeat_interleave(len(B_GRID_DEG))
        b = torch.tensor(B_GRID_DEG).repeat(len(F_GRID_HZ))
        self._grid_fb = torch.stack([f, b], dim=-1)  # [28, 2]
        self._grid_vw = self.forward(f, b)  # [28, 2], cached: discrete steps skip the MLP
        # Inverse tables depend only on F_s: shared by every model on the same ForwardModel
        # (every env of a process uses the shipped one), so each is built once per process.
        self._inverse_cache = _INVERSE_CACHES.setdefault(id(self.forward), {"_fwd": self.forward})

    @staticmethod
    def action_to_command(action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Continuous action [..., 2] -> (f Hz, b deg), each [...]; actions are clamped."""
        a = action.clamp(-1.0, 1.0)
        f_mid = 0.5 * (F_RANGE_HZ[0] + F_RANGE_HZ[1])
        f_half = 0.5 * (F_RANGE_HZ[1] - F_RANGE_HZ[0])
        return f_mid + f_half * a[..., 0], B_RANGE_DEG[1] * a[..., 1]

    @staticmethod
    def command_to_action(f_hz: torch.Tensor, b_deg: torch.Tensor) -> torch.Tensor:
        """(f Hz, b deg) [...] -> continuous action [..., 2] (inverse of action_to_command)."""
        f_mid = 0.5 * (F_RANGE_HZ[0] + F_RANGE_HZ[1])
        f_half = 0.5 * (F_RANGE_HZ[1] - F_RANGE_HZ[0])
        a = torch.stack([(f_hz - f_mid) / f_half, b_deg / B_RANGE_DEG[1]], dim=-1)
        return a.clamp(-1.0, 1.0)  # rounding at the box edges (1.2 Hz -> 1.0000001)

    def discrete_to_command(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Grid index [...] -> (f Hz, b deg)."""
        fb = self._grid_fb.to(index.device)[index.long().clamp(0, self.n_discrete - 1)]
        return fb[..., 0], fb[..., 1]

    def grid_action(self, index: torch.Tensor, discrete: bool) -> torch.Tensor:
        """Grid index [...] -> the env action for that grid point (index or [..., 2])."""
        if discrete:
            return index.long()
        f, b = self.discrete_to_command(index)
        return self.command_to_action(f, b)

    def hold_index(self) -> int:
        """The slowest, tightest command: f = 0.5 Hz (i = 0), b = +30 deg (j = 6), k = 6."""
        i = F_GRID_HZ.index(min(F_GRID_HZ))
        j = B_GRID_DEG.index(max(B_GRID_DEG))
        return len(B_GRID_DEG) * i + j

    def cpg_command(
        self, action: torch.Tensor, limits: Limits | None = None, discrete: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Action [..., 2] (continuous) or [...] (grid index) -> (f Hz, bias rad) [...] float64.

        The model's own command (f, b), b converted to radians: the CPG plays exactly what the
        model was told. The robot's speed/yaw factors act on F_s's output, so ``limits`` are
        not needed.
        """
        if discrete:
            f, b = self.discrete_to_command(action)
        else:
            f, b = self.action_to_command(action)
        return f.double(), torch.deg2rad(b.double())

    def velocities(self, action: torch.Tensor, limits: Limits) -> torch.Tensor:
        """Noise-free (v, omega) [..., N, 2] for continuous [..., N, 2] or discrete [..., N]."""
        if action.is_floating_point():
            f, b = self.action_to_command(action)
            vw = self.forward(f, b).to(action.device)
        else:
            vw = self._grid_vw.to(action.device)[action.long().clamp(0, self.n_discrete - 1)]
        scale = torch.stack([limits.speed_factor, limits.yaw_factor], dim=-1)
        return vw * scale

    def step(
        self,
        pose: torch.Tensor,
        action: torch.Tensor,
        limits: Limits,
        generator: torch.Generator | None = None,
        noise: bool = True,
    ) -> torch.Tensor:
        """pose [..., N, 3], action [..., N, 2] (continuous) or [..., N] (discrete index)."""
        v, w = self.noisy_velocities(action, limits, generator, noise)
        return unicycle(pose, v, w, self.dt)

    def noisy_velocities(
        self,
        action: torch.Tensor,
        limits: Limits,
        generator: torch.Generator | None = None,
        noise: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(v m/s, omega rad/s) [..., N] of one step: :meth:`velocities` plus the Gaussian
        noise (sigma_v, sigma_omega) drawn from ``generator`` (one draw [..., N, 2])."""
        vw = self.velocities(action, limits)
        v, w = vw[..., 0], vw[..., 1]
        if noise and (self.sigma_v > 0 or self.sigma_omega > 0):
            eps = torch.randn(vw.shape, generator=generator, device=vw.device)
            v = v + self.sigma_v * eps[..., 0]
            w = w + self.sigma_omega * eps[..., 1]
        return v, w

    def max_step_length(self, limits: Limits, noise_sigmas: float = 5.0) -> torch.Tensor:
        """Largest displacement of one step, [N] m (fastest grid speed plus 5 sigma of noise)."""
        v_top = self._dense_grid()[1][:, 0].max()
        return (v_top * limits.speed_factor + noise_sigmas * self.sigma_v) * self.dt

    # -- inverse of F_s, used by the backstepping tracker -------------------------------------

    def _dense_grid(self, n_f: int = 36, n_b: int = 61) -> tuple[torch.Tensor, torch.Tensor]:
        """(commands [n_f*n_b, 2] (f Hz, b deg), their F_s velocities [n_f*n_b, 2]), cached."""
        key = f"{n_f}x{n_b}"
        if key not in self._inverse_cache:
            f = torch.linspace(*F_RANGE_HZ, n_f)
            b = torch.linspace(*B_RANGE_DEG, n_b)
            ff, bb = torch.meshgrid(f, b, indexing="ij")
            fb = torch.stack([ff.reshape(-1), bb.reshape(-1)], dim=-1)
            self._inverse_cache[key] = (fb, self.forward(fb[:, 0], fb[:, 1]))
        return self._inverse_cache[key]

    # Lookup table of the inverse over unscaled requests: v in V_SPAN m/s, omega in W_SPAN rad/s.
    V_SPAN = (-0.3, 0.9)
    W_SPAN = (-3.0, 3.0)
    TABLE_SIZE = 257

    def _inverse_table(self) -> torch.Tensor:
        """[S, S, 2] (f Hz, b deg) minimising the weighted error for each table request.

        Built once per F_s by an exact search over the dense 36 x 61 grid plus a 5 x 5
        refinement (the error expands into one matrix product, so the build takes ~1 s).
        """
        if "table" not in self._inverse_cache:
            S = self.TABLE_SIZE
            v = torch.linspace(*self.V_SPAN, S)
            w = torch.linspace(*self.W_SPAN, S)
            vv, ww = torch.meshgrid(v, w, indexing="ij")
            f, b = self._inverse_search(vv.reshape(-1), ww.reshape(-1))
            self._inverse_cache["table"] = torch.stack([f, b], -1).reshape(S, S, 2)
        return self._inverse_cache["table"]

    def _inverse_search(
        self, v: torch.Tensor, w: torch.Tensor, weights: tuple[float, float] = INVERSE_WEIGHTS
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact grid search + refinement for unscaled requests v, w [M] -> (f, b) [M]."""
        fb, vw = self._dense_grid()
        wt = torch.tensor(weights)
        target = torch.stack([v, w], -1) * wt  # [M, 2]
        grid = vw * wt  # [G, 2]
        best = torch.empty(target.shape[0], 2)
        chunk = 65536
        g2 = (grid**2).sum(-1)
        for s in range(0, target.shape[0], chunk):
            t = target[s : s + chunk]
            err = g2[None] - 2 * t @ grid.T  # |t|^2 is constant per row
            best[s : s + chunk] = fb[err.argmin(dim=1)]
        df = (F_RANGE_HZ[1] - F_RANGE_HZ[0]) / 35
        db = (B_RANGE_DEG[1] - B_RANGE_DEG[0]) / 60
        offs = torch.linspace(-0.5, 0.5, 5)
        of, ob = torch.meshgrid(offs * df, offs * db, indexing="ij")
        stencil = torch.stack([of.reshape(-1), ob.reshape(-1)], -1)
        out = torch.empty_like(best)
        for s in range(0, target.shape[0], chunk):
            cand = best[s : s + chunk, None, :] + stencil[None]
            cand[..., 0] = cand[..., 0].clamp(*F_RANGE_HZ)
            cand[..., 1] = cand[..., 1].clamp(*B_RANGE_DEG)
            pred = self.forward(cand[..., 0], cand[..., 1]) * wt
            err = ((pred - target[s : s + chunk, None]) ** 2).sum(-1)
            out[s : s + chunk] = cand[torch.arange(cand.shape[0]), err.argmin(dim=1)]
        return out[:, 0], out[:, 1]

    def inverse(
        self, v: torch.Tensor, omega: torch.Tensor, limits: Limits | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Requested (v m/s, omega rad/s) [..., N] -> admissible (f Hz, b deg) [..., N].

        Returns the command whose predicted velocities (after the robot's speed/yaw factors)
        are closest to the request in the weighted distance
        ``((v_pred - v)/0.35)^2 + ((omega_pred - omega)/1.2)^2``, over the admissible box.
        The answer is the nearest entry of a precomputed 257 x 257 table over requests (cells
        of 4.7 mm/s x 0.023 rad/s: an achievable request is met to about one cell); requests
        outside the table's span are clamped to it. One gather per call, so the tracker costs
        almost nothing on the env's hot path.
        """
        shape = same_or_broadcast(v.shape, omega.shape)
        if limits is not None:
            sv = limits.speed_factor.to(v.device)
            sw = limits.yaw_factor.to(v.device)
        else:
            sv = sw = torch.ones((), device=v.device)
        # pred*scale ~ req  <=>  pred ~ req/scale; the table is indexed by the unscaled request
        # (an approximation of the scaled metric when factors differ from 1, exact otherwise).
        vq = (v / sv).expand(shape)
        wq = (omega / sw).expand(shape)
        table = self._inverse_table().to(v.device)
        S = self.TABLE_SIZE
        # nearest table entry (interpolating would blend the two sides of the inverse's
        # discontinuities, e.g. where the best command switches between bias signs)
        iv = ((vq - self.V_SPAN[0]) / (self.V_SPAN[1] - self.V_SPAN[0]) * (S - 1)).round()
        iw = ((wq - self.W_SPAN[0]) / (self.W_SPAN[1] - self.W_SPAN[0]) * (S - 1)).round()
        fb = table[iv.clamp(0, S - 1).long(), iw.clamp(0, S - 1).long()]
        return fb[..., 0], fb[..., 1]

    def velocity_to_action(
        self, v: torch.Tensor, omega: torch.Tensor, limits: Limits, discrete: bool = False
    ) -> torch.Tensor:
        """Requested (v, omega) [..., N] -> continuous action [..., N, 2] or grid index [..., N]."""
        if discrete:
            scale = torch.stack([limits.speed_factor, limits.yaw_factor], dim=-1)
            grid = self._grid_vw.to(v.device)  # [28, 2]
            pred = grid * scale[..., None, :]  # [N, 28, 2] broadcast against [..., N]
            req = torch.stack([v, omega], dim=-1)[..., None, :]
            w = torch.tensor(INVERSE_WEIGHTS, device=v.device)
            return (((pred - req) * w) ** 2).sum(-1).argmin(-1)
        f, b = self.inverse(v, omega, limits)
        return self.command_to_action(f, b)


# --------------------------------------------------------------------------------------------
# P1's waypoint actions on the data-driven robot
# --------------------------------------------------------------------------------------------


def step_arc_velocity(
    dpsi: torch.Tensor, dd: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The one-decision tracker: (v m/s, omega rad/s) [...] that carry a robot to the
    waypoint of a tail-beat step, dd m ahead at bearing dpsi rad in its own frame, in dt s.

    The data-driven model integrates the unicycle with the midpoint heading (the chord of
    the arc at psi + omega dt / 2, of length v dt), so the constant command::

        v = dd / dt,   omega = 2 dpsi / dt

    lands exactly on the waypoint p + dd [cos(psi + dpsi), sin(psi + dpsi)] (noise-free and
    within F_s's range), ending with heading psi + 2 dpsi. It is the backstepping law
    (:func:`shoal.robot.tracker.backstepping`) on the reference arc through the waypoint at
    the decision instant: that reference starts at the robot, so the errors are zero and the
    law returns its feedforward (v_r, omega_r). The result depends on the action only (the
    waypoint is
    relative to the robot), so base station and simulator compute the same command.
    """
    return dd / dt, 2.0 * dpsi / dt


@dataclass
class TrackedTailBeatModel:
    """P1's tail-beat actions driving the data-driven robot (scenario ``model: tracked``).

    The policy acts as on :class:`~shoal.robot.motion.TailBeatModel` (the same continuous box,
    the same 15-point grid, the same per-robot bounds from ``omega_max``, ``dd_min`` and the
    speed factor); each action is a waypoint that :func:`step_arc_velocity` turns into a
    requested (v, omega), and the inverse of F_s (``DataDrivenModel.velocity_to_action``,
    per robot's speed and yaw factors) into the CPG command (f Hz, b) that the data-driven
    model then executes, with its noise and, when the scenario sets one, its command lag. So
    a P1 team trains and is evaluated on the robot it will drive, and the runtime sends the
    same (f, b) (``cpg_command``) that the simulation played. Requests beyond F_s's range
    saturate (its top speed, about 0.34 m/s, is below P1's 0.58 m/s).
    """

    dt: float = 1.0
    sigma_v: float = 0.02
    sigma_omega: float = 0.05
    forward: ForwardModel | None = None
    name: ClassVar[str] = "tracked"
    action_encoding: ClassVar[str] = TailBeatModel.action_encoding  # P1's, on P2's robot
    n_discrete: ClassVar[int] = TailBeatModel.n_discrete
    action_dim: ClassVar[int] = TailBeatModel.action_dim
    fast_indices: ClassVar[tuple[int, ...]] = TailBeatModel.fast_indices

    def __post_init__(self) -> None:
        self.waypoints = TailBeatModel(dt=self.dt)
        self.robot = DataDrivenModel(
            dt=self.dt, sigma_v=self.sigma_v, sigma_omega=self.sigma_omega, forward=self.forward
        )

    def robot_action(self, action: torch.Tensor, limits: Limits) -> torch.Tensor:
        """Tail-beat action [..., N, 2] (continuous) or [..., N] (grid index) -> the
        data-driven robot's continuous action [..., N, 2] that executes its waypoint."""
        if not action.is_floating_point():
            action = self.waypoints.discrete_to_continuous(action)
        dpsi, dd = self.waypoints.native(action, limits)
        v, omega = step_arc_velocity(dpsi, dd, self.dt)
        return self.robot.velocity_to_action(v, omega, limits, discrete=False)

    def step(
        self,
        pose: torch.Tensor,
        action: torch.Tensor,
        limits: Limits,
        generator: torch.Generator | None = None,
        noise: bool = True,
    ) -> torch.Tensor:
        """pose [..., N, 3], tail-beat action -> next pose [..., N, 3] of the data-driven robot."""
        return self.robot.step(pose, self.robot_action(action, limits), limits, generator, noise)

    def noisy_velocities(
        self,
        action: torch.Tensor,
        limits: Limits,
        generator: torch.Generator | None = None,
        noise: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(v m/s, omega rad/s) [..., N] the robot swims for a tail-beat action (the command
        lag and domain randomisation act on these, as for the data-driven model)."""
        return self.robot.noisy_velocities(
            self.robot_action(action, limits), limits, generator, noise
        )

    def velocity_to_action(
        self, v: torch.Tensor, omega: torch.Tensor, limits: Limits, discrete: bool = False
    ) -> torch.Tensor:
        """Requested (v, omega) [..., N] -> the tail-beat action whose waypoint asks for it
        (dd = v dt, dpsi = omega dt / 2: :func:`step_arc_velocity` inverted)."""
        return self.waypoints.velocity_to_action(v, 0.5 * omega, limits, discrete=discrete)

    def grid_action(self, index: torch.Tensor, discrete: bool) -> torch.Tensor:
        """Grid index [...] -> the env action for that grid point (index or [..., 2])."""
        return self.waypoints.grid_action(index, discrete)

    def hold_index(self) -> int:
        """The tail-beat grid's tightest turn at the shortest step."""
        return self.waypoints.hold_index()

    def max_step_length(self, limits: Limits) -> torch.Tensor:
        """Largest displacement of one step, [N] m: the data-driven robot's."""
        return self.robot.max_step_length(limits)

    def max_step_length_nominal(self) -> float:
        """Largest noise-free step of a robot with speed factor 1, m."""
        return self.robot.max_step_length_nominal()

    def cpg_command(
        self, action: torch.Tensor, limits: Limits | None = None, discrete: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Tail-beat action [..., N, 2] or grid index [..., N] -> (f Hz, bias rad) [..., N]
        float64: the command the simulation plays for it. ``limits`` are required (the
        waypoint's bounds and the inverse of F_s are per robot)."""
        if limits is None:
            raise ValueError("the tracked model's command depends on each robot's limits")
        act = action.long() if discrete else action
        return self.robot.cpg_command(self.robot_action(act, limits), limits, discrete=False)


# --------------------------------------------------------------------------------------------
# name -> model
# --------------------------------------------------------------------------------------------

# model name -> what its actions mean (``action_encoding``): a policy trained on one model
# plays another only where this agrees (tailbeat and tracked share P1's waypoint actions)
ACTION_ENCODING: dict[str, str] = {
    m.name: m.action_encoding for m in (DataDrivenModel, TailBeatModel, TrackedTailBeatModel)
}


def build_model(cfg: ModelSettings, dt: float) -> MotionModel:
    """The motion model ``cfg`` names (``cfg.model``; a scenario's ``robots``), with its noise
    and F_s weights, stepping ``dt`` s per decision.

    Raises ValueError on a name outside :data:`MODEL_NAMES`.
    """
    if cfg.model == "tailbeat":
        fwd = ForwardModel.load(cfg.dynamics_weights) if cfg.dynamics_weights else None
        return TailBeatModel(dt=dt, forward=fwd)
    if cfg.model == "datadriven":
        fwd = ForwardModel.load(cfg.dynamics_weights) if cfg.dynamics_weights else None
        return DataDrivenModel(dt=dt, sigma_v=cfg.sigma_v, sigma_omega=cfg.sigma_omega, forward=fwd)
    if cfg.model == "tracked":
        fwd = ForwardModel.load(cfg.dynamics_weights) if cfg.dynamics_weights else None
        return TrackedTailBeatModel(
            dt=dt, sigma_v=cfg.sigma_v, sigma_omega=cfg.sigma_omega, forward=fwd
        )
    expected = ", ".join(repr(n) for n in MODEL_NAMES)
    raise ValueError(f"unknown motion model {cfg.model!r} (expected {expected})")
