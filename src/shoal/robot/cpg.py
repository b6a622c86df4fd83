"""Central pattern generator (docs/robot.md): a chain of amplitude-controlled phase oscillators.

For joint i of a J-joint tail (Ijspeert's form)::

    dphi_i/dt = 2*pi*f + sum_j w * r_j * sin(phi_j - phi_i - lag_ij)
    d2r_i/dt2 = a_r * (a_r/4 * (R_i - r_i) - dr_i/dt)
    d2x_i/dt2 = a_x * (a_x/4 * (X_i - x_i) - dx_i/dt)
    theta_i   = x_i + r_i * sin(phi_i)

Neighbours only are coupled: joint i lags joint i-1 by ``lag`` (lag_{i,i-1} = +lag,
lag_{i,i+1} = -lag), so in steady state phi_{i-1} - phi_i = lag. Amplitude and offset follow
critically damped second-order dynamics, so a jump of f, R or X never makes theta jump.

Batched over robots: every state tensor is [B, J]. Integration is classical RK4 at ``dt_int``
(default 10 ms); :meth:`CPG.advance` runs as many steps as a decision period needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from shoal.robot.spec import PROTOTYPE


@dataclass(frozen=True)
class CPGParams:
    """Constants of the oscillator network (the defaults docs/robot.md gives)."""

    n_joints: int = PROTOTYPE.n_joints
    a_r: float = 20.0  # 1/s, amplitude convergence rate
    a_x: float = 20.0  # 1/s, offset convergence rate
    coupling: float = 5.0  # w, coupling weight between neighbours
    lag: float = 0.7  # rad, phase lag of joint i behind joint i-1
    dt_int: float = 0.01  # s, integration step


def default_amplitudes(n_joints: int = PROTOTYPE.n_joints) -> torch.Tensor:
    """Per-joint amplitudes R_i in rad, [J]: growing linearly to the tail amplitude at the tip."""
    tip = math.radians(PROTOTYPE.tail_amplitude_deg)
    return tip * torch.arange(1, n_joints + 1, dtype=torch.float32) / n_joints


class CPG:
    """A batch of B tails, each a chain of J coupled oscillators.

    State (all [B, J]): phase ``phi`` (rad), amplitude ``r`` and its rate ``dr``, offset ``x``
    and its rate ``dx``. Commands: ``freq`` [B] in Hz, ``amplitude`` [B, J] in rad,
    ``offset`` [B] in rad (the bias b applied to every joint).
    """

    def __init__(
        self,
        batch: int,
        params: CPGParams | None = None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float64,
    ) -> None:
        self.p = params or CPGParams()
        J = self.p.n_joints
        self.batch = batch
        self.device = torch.device(device)
        self.dtype = dtype
        idx = torch.arange(J, device=self.device)
        # adj[i, j] = 1 for neighbours; lag[i, j] = +lag for j = i-1, -lag for j = i+1.
        diff = idx[None, :] - idx[:, None]  # j - i
        self.adj = (diff.abs() == 1).to(dtype)
        self.lag_matrix = torch.where(diff == -1, self.p.lag, -self.p.lag).to(dtype) * self.adj
        z = torch.zeros(batch, J, device=self.device, dtype=dtype)
        # Start with the commanded phase lags so only amplitude/offset transients remain.
        self.phi = (-self.p.lag * idx.to(dtype)).expand(batch, J).clone()
        self.r, self.dr, self.x, self.dx = z.clone(), z.clone(), z.clone(), z.clone()
        self.freq = torch.zeros(batch, device=self.device, dtype=dtype)
        self.amplitude = z.clone()
        self.offset = torch.zeros(batch, device=self.device, dtype=dtype)
        self.time = 0.0

    def command(
        self,
        freq: torch.Tensor | float,
        offset: torch.Tensor | float,
        amplitude: torch.Tensor | None = None,
    ) -> None:
        """Set the targets: freq [B] Hz, offset [B] rad, amplitude [B, J] or [J] rad.

        The default amplitude is :func:`default_amplitudes`. A frequency of 0 stops the
        oscillation (the tail converges to the offset), which is the runtime's stop command.
        """
        B, J = self.batch, self.p.n_joints
        kw = {"device": self.device, "dtype": self.dtype}
        self.freq = torch.as_tensor(freq, **kw).expand(B).clone()
        self.offset = torch.as_tensor(offset, **kw).expand(B).clone()
        if amplitude is None:
            amplitude = default_amplitudes(J)
        amp = torch.as_tensor(amplitude, **kw).expand(B, J).clone()
        # A stopped tail (f = 0) holds still at its offset.
        self.amplitude = torch.where(self.freq[:, None] > 0, amp, torch.zeros_like(amp))

    def _deriv(
        self,
        phi: torch.Tensor,
        r: torch.Tensor,
        dr: torch.Tensor,
        x: torch.Tensor,
        dx: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        # sin(phi_j - phi_i - lag_ij), summed over neighbours j, weighted by r_j.
        phase_diff = phi[:, None, :] - phi[:, :, None] - self.lag_matrix  # [B, i, j]
        coupling = (self.p.coupling * self.adj * r[:, None, :] * torch.sin(phase_diff)).sum(-1)
        dphi = 2 * math.pi * self.freq[:, None] + coupling
        ddr = self.p.a_r * (self.p.a_r / 4 * (self.amplitude - r) - dr)
        ddx = self.p.a_x * (self.p.a_x / 4 * (self.offset[:, None] - x) - dx)
        return dphi, dr, ddr, dx, ddx

    def step(self) -> torch.Tensor:
        """Advance one integration step (RK4, dt_int). Returns joint angles theta [B, J] rad."""
        h = self.p.dt_int
        s0 = (self.phi, self.r, self.dr, self.x, self.dx)
        k1 = self._deriv(*s0)
        k2 = self._deriv(*(s + 0.5 * h * k for s, k in zip(s0, k1, strict=True)))
        k3 = self._deriv(*(s + 0.5 * h * k for s, k in zip(s0, k2, strict=True)))
        k4 = self._deriv(*(s + h * k for s, k in zip(s0, k3, strict=True)))
        new = [
            s + h / 6 * (a + 2 * b + 2 * c + d)
            for s, a, b, c, d in zip(s0, k1, k2, k3, k4, strict=True)
        ]
        self.phi, self.r, self.dr, self.x, self.dx = new
        self.time += h
        return self.theta()

    def theta(self) -> torch.Tensor:
        """Joint angles theta_i = x_i + r_i sin(phi_i), [B, J] rad."""
        return self.x + self.r * torch.sin(self.phi)

    def advance(self, duration: float) -> torch.Tensor:
        """Run for ``duration`` seconds; returns the joint-angle trace [steps, B, J] rad."""
        steps = max(1, round(duration / self.p.dt_int))
        return torch.stack([self.step() for _ in range(steps)])
