"""CPG (docs/robot.md): frequency, amplitude, offset, smoothness, phase lag, and the ODE itself."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from shoal.robot.cpg import CPG, CPGParams, default_amplitudes


def run(cpg: CPG, seconds: float) -> np.ndarray:
    return cpg.advance(seconds).numpy()  # [T, B, J]


def zero_crossing_freq(signal: np.ndarray, dt: float) -> float:
    s = signal - signal.mean()
    up = np.nonzero((s[:-1] < 0) & (s[1:] >= 0))[0]
    # linear interpolation of crossing instants
    t = (up + (-s[up] / (s[up + 1] - s[up]))) * dt
    return (len(t) - 1) / (t[-1] - t[0])


@pytest.mark.parametrize("freq", [0.5, 0.8, 1.2])
def test_frequency_amplitude_offset(freq):
    cpg = CPG(batch=1)
    offset = math.radians(12.0)
    amp = default_amplitudes()
    cpg.command(freq, offset)
    run(cpg, 4.0)  # transients (a_r = 20/s decays within ~1 s)
    trace = run(cpg, 10.0)[:, 0]  # [T, J]
    for j in range(trace.shape[1]):
        f_meas = zero_crossing_freq(trace[:, j], cpg.p.dt_int)
        assert abs(f_meas - freq) / freq < 0.02
        half_range = 0.5 * (trace[:, j].max() - trace[:, j].min())
        assert abs(half_range - float(amp[j])) / float(amp[j]) < 0.02
        assert abs(trace[:, j].mean() - offset) / offset < 0.02


def test_step_change_gives_no_jump():
    cpg = CPG(batch=1)
    cpg.command(0.5, math.radians(-20))
    before = run(cpg, 3.0)[:, 0]
    steady_inc = np.abs(np.diff(before, axis=0)).max()
    cpg.command(1.2, math.radians(25))  # jump both f and b
    after = run(cpg, 3.0)[:, 0]
    joined = np.concatenate([before[-1:], after])
    inc = np.abs(np.diff(joined, axis=0))
    # The first step after the command moves no more than a steady step before it...
    assert inc[0].max() <= 1.05 * steady_inc
    # ...and no step ever exceeds the steady increment at the new frequency (bounded slope).
    cpg2 = CPG(batch=1)
    cpg2.command(1.2, math.radians(25))
    run(cpg2, 4.0)
    steady_fast = np.abs(np.diff(run(cpg2, 3.0)[:, 0], axis=0)).max()
    assert inc.max() <= 1.2 * steady_fast


def test_neighbouring_joints_keep_phase_lag():
    params = CPGParams()
    cpg = CPG(batch=1, params=params)
    freq = 0.8
    cpg.command(freq, 0.0)
    run(cpg, 4.0)
    trace = run(cpg, 10.0)[:, 0]  # [T, J]
    t = np.arange(trace.shape[0]) * params.dt_int
    # phase of each joint's oscillation by complex demodulation at f
    z = (trace * np.exp(-2j * math.pi * freq * t)[:, None]).sum(0)
    phase = np.angle(z)
    lags = np.angle(np.exp(1j * (phase[:-1] - phase[1:])))
    np.testing.assert_allclose(lags, params.lag, rtol=0.02)


def test_rk4_matches_the_odes_integrated_by_scipy():
    """Integrate docs/robot.md's CPG equations independently (scipy, tight tolerance); compare."""
    p = CPGParams()
    J = p.n_joints
    freq, offset = 1.0, 0.3
    R = default_amplitudes(J).double().numpy()
    lag = np.zeros((J, J))
    adj = np.zeros((J, J))
    for i in range(J):
        for j in (i - 1, i + 1):
            if 0 <= j < J:
                adj[i, j] = 1
                lag[i, j] = p.lag if j == i - 1 else -p.lag

    def rhs(_t, y):
        phi, r, dr, x, dx = y.reshape(5, J)
        coup = (p.coupling * adj * r[None, :] * np.sin(phi[None, :] - phi[:, None] - lag)).sum(1)
        return np.concatenate(
            [
                2 * math.pi * freq + coup,
                dr,
                p.a_r * (p.a_r / 4 * (R - r) - dr),
                dx,
                p.a_x * (p.a_x / 4 * (offset - x) - dx),
            ]
        )

    cpg = CPG(batch=1, params=p)
    y0 = np.concatenate([cpg.phi[0].numpy(), np.zeros(4 * J)])
    cpg.command(freq, offset)
    trace = run(cpg, 3.0)[:, 0]
    t_eval = (np.arange(trace.shape[0]) + 1) * p.dt_int
    sol = solve_ivp(rhs, (0, t_eval[-1]), y0, t_eval=t_eval, rtol=1e-10, atol=1e-12)
    phi, r, _, x, _ = sol.y.reshape(5, J, -1)
    theta_ref = (x + r * np.sin(phi)).T
    assert np.abs(trace - theta_ref).max() < 1e-5


def test_batched_equals_single_and_stop_command():
    freqs = torch.tensor([0.5, 0.9, 1.2])
    offs = torch.tensor([-0.3, 0.0, 0.4])
    batch = CPG(batch=3)
    batch.command(freqs, offs)
    tb = run(batch, 2.0)
    for k in range(3):
        one = CPG(batch=1)
        one.command(freqs[k : k + 1], offs[k : k + 1])
        np.testing.assert_allclose(run(one, 2.0)[:, 0], tb[:, k], atol=1e-12)
    # f = 0 is the stop command: the tail settles at its offset with no oscillation.
    batch.command(0.0, 0.1)
    tail = run(batch, 4.0)[-100:]
    assert np.abs(tail - 0.1).max() < 1e-3
