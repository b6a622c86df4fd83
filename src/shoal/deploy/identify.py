"""Sim-to-real identification from session logs: the command-response lag and the noise.

What the simulator assumes of a robot, estimated from what a pool trial (or a dry run) logged:
its poses at the tracker's rate and the command frames it received. The model, per commanded
robot and per command interval (from one command frame to the next, time s from the frame):

    omega(s) = omega_i + (omega_prev - omega_i) exp(-s / lag)
    v(s)     = v_i     + (v_prev     - v_i)     exp(-s / lag)

a first-order settle from the velocities it had into the command's steady (v_i, omega_i),
which are the command's F_s velocities plus one Gaussian draw per interval (sigma_v,
sigma_omega), as the environment's noise model draws them per decision step. Integrated, the
heading and the distance along the path are linear in (c, x_i, x_prev) for a given lag:

    psi(s) = c + omega_i s + (omega_prev - omega_i) lag (1 - exp(-s / lag))

so for each lag on a grid every interval is a least-squares fit of its samples; x_prev is
what the previous interval of the same robot ended with (fitted, relaxed over its span), so
each lag fits the same parameters (intercept and steady velocity) and the lag is the one with
the smallest total residual (heading and path length each normalised by their residual at
lag 0, then summed). sigma_v / sigma_omega are the pooled
spread of the fitted steady (v_i, omega_i) over the intervals of one command (a grid policy
repeats its commands), divided by the robot's speed / yaw factor. Intervals: percentile
bootstrap over the intervals (``boot`` resamples).

Rejected: intervals that are not a normal command followed by one, shorter than half a
decision step, with fewer than ``min_samples`` pose samples, or with a sample within
``wall_margin_m`` of the wall (the pool clamps the motion there).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from shoal.config import ScenarioConfig, from_dict
from shoal.deploy.session_log import Session, commands_and_tracks
from shoal.robot.dynamics import ForwardModel, default_forward_model
from shoal.robot.motion import build_model

LAG_GRID_S = np.concatenate([[0.0], np.geomspace(0.01, 1.0, 60)])  # candidate lags (s)


@dataclass
class _Interval:
    key: tuple[float, float]  # the command (f Hz to 1 mHz, b rad to 1e-4)
    robot: int  # its robot id
    factors: tuple[float, float]  # the robot's speed and yaw factors
    s: np.ndarray  # [K] s since the command frame
    psi: np.ndarray  # [K] unwrapped heading (rad)
    path: np.ndarray  # [K] distance travelled along the samples (m)
    span: float  # s from this command frame to the next
    follows: bool  # the robot's previous kept interval ended at this one's frame


def _intervals(
    session: Session, min_samples: int = 5, wall_margin_m: float = 0.05
) -> tuple[list[_Interval], dict[str, int]]:
    log = commands_and_tracks(session)
    frames, tracks, dt, (hw, hh) = log.frames, log.tracks, log.dt, log.half
    out: list[_Interval] = []
    dropped: dict[str, int] = defaultdict(int)
    for rid, fr in frames.items():
        if len(tracks[rid]) < min_samples:
            continue
        arr = np.asarray(sorted(tracks[rid]), dtype=np.float64)
        ts, xy, psi = arr[:, 0], arr[:, 1:3], np.unwrap(arr[:, 3])
        sv, sw = log.factor(rid)
        last_end = None
        for a, b in zip(fr, fr[1:], strict=False):
            if a["flags"] or b["flags"] or a["f"] <= 0:
                dropped["stopped"] += 1
                continue
            if b["t"] - a["t"] < 0.5 * dt:
                dropped["short"] += 1
                continue
            m = (ts >= a["t"]) & (ts < b["t"])
            if int(m.sum()) < min_samples:
                dropped["few_poses"] += 1
                continue
            p = xy[m]
            if np.any(np.abs(p[:, 0]) > hw - wall_margin_m) or np.any(
                np.abs(p[:, 1]) > hh - wall_margin_m
            ):
                dropped["wall"] += 1
                continue
            steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
            out.append(
                _Interval(
                    key=(round(float(a["f"]), 3), round(float(a["b"]), 4)),
                    robot=int(rid),
                    factors=(float(sv), float(sw)),
                    s=ts[m] - a["t"],
                    psi=psi[m],
                    path=np.concatenate([[0.0], np.cumsum(steps)]),
                    span=float(b["t"] - a["t"]),
                    follows=last_end is not None and last_end == a["t"],
                )
            )
            last_end = b["t"]
    return out, dict(dropped)


def _fit_chain(ivs: list[_Interval], lag: float) -> np.ndarray:
    """[I, 4]: (heading SSE, path SSE, omega_i, v_i) of every interval for one lag.

    Within a run of consecutive intervals of one robot the velocity the robot starts an
    interval with is the one the previous interval ended with (its fitted steady velocity,
    relaxed from its own start over its span); an interval that follows none fits that start
    freely. So every lag fits the same number of parameters per interval (the intercept and
    the steady velocity), and the residuals compare fairly across lags."""
    out = np.zeros((len(ivs), 4))
    prev: tuple[np.ndarray, np.ndarray] | None = None  # (steady, start) of heading, path
    for i, iv in enumerate(ivs):
        s = iv.s
        e = np.exp(-s / lag) if lag > 0 else np.zeros_like(s)
        g = lag * (1 - e) if lag > 0 else np.zeros_like(s)
        start = None
        if iv.follows and prev is not None:
            steady, begin = prev
            decay = math.exp(-ivs[i - 1].span / lag) if lag > 0 else 0.0
            start = steady + (begin - steady) * decay
        steady_now, begin_now = np.zeros(2), np.zeros(2)
        for k, y in enumerate((iv.psi, iv.path)):
            if start is None:  # free start: y = c + x (s - g) + x0 g
                A = np.stack([np.ones_like(s), s - g, g], 1)
                coef, *_ = np.linalg.lstsq(A, y, rcond=None)
                x0 = float(coef[2]) if lag > 0 else float(coef[1])
            else:  # y - x0 g = c + x (s - g)
                A = np.stack([np.ones_like(s), s - g], 1)
                coef, *_ = np.linalg.lstsq(A, y - start[k] * g, rcond=None)
                x0 = float(start[k])
            fit = A @ coef + (0.0 if start is None else start[k] * g)
            out[i, k] = float(((fit - y) ** 2).sum())
            steady_now[k], begin_now[k] = float(coef[1]), x0
        out[i, 2], out[i, 3] = steady_now
        prev = (steady_now, begin_now)
    return out


def identify(session: Session, boot: int = 200, seed: int = 0) -> dict[str, Any]:
    """The lag (s), sigma_v (m/s) and sigma_omega (rad/s) of the robots of one session log,
    each with a 95 % bootstrap interval, and what was used (see the module docstring).
    ValueError when too few intervals are usable."""
    ivs, dropped = _intervals(session)
    if len(ivs) < 10:
        raise ValueError(
            f"identification needs at least 10 clean command intervals, the log has {len(ivs)} "
            f"(dropped: {dropped})"
        )
    G = len(LAG_GRID_S)
    sse_psi = np.zeros((len(ivs), G))
    sse_path = np.zeros((len(ivs), G))
    omega = np.zeros((len(ivs), G))
    speed = np.zeros((len(ivs), G))
    for j, lag in enumerate(LAG_GRID_S):
        fits = _fit_chain(ivs, float(lag))
        sse_psi[:, j], sse_path[:, j], omega[:, j], speed[:, j] = fits.T
    sv = np.array([iv.factors[0] for iv in ivs])
    sw = np.array([iv.factors[1] for iv in ivs])
    keys = [iv.key for iv in ivs]

    def estimate(rows: np.ndarray) -> tuple[float, float, float]:
        tot_psi, tot_path = sse_psi[rows].sum(0), sse_path[rows].sum(0)
        score = tot_psi / max(tot_psi[0], 1e-12) + tot_path / max(tot_path[0], 1e-12)
        j = int(np.argmin(score))
        groups: dict[tuple[float, float], list[int]] = defaultdict(list)
        for r in rows:
            groups[keys[r]].append(int(r))
        dv = dw = 0.0
        dof = 0
        for members in groups.values():
            if len(members) < 2:
                continue
            m = np.asarray(members)
            v, w = speed[m, j] / sv[m], omega[m, j] / sw[m]
            dv += float(((v - v.mean()) ** 2).sum())
            dw += float(((w - w.mean()) ** 2).sum())
            dof += len(m) - 1
        if dof == 0:
            return float(LAG_GRID_S[j]), math.nan, math.nan
        return float(LAG_GRID_S[j]), math.sqrt(dv / dof), math.sqrt(dw / dof)

    everyone = np.arange(len(ivs))
    moved = max(float(np.ptp(iv.psi)) + float(iv.path[-1] - iv.path[0]) for iv in ivs)
    if moved < 1e-6:
        # no heading change nor distance in any interval: every lag fits to round-off, and
        # the lag is not identifiable from the log
        raise ValueError(
            "the logged robots do not move: their lag cannot be identified (a session with "
            "the robots swimming is needed)"
        )
    lag, sigma_v, sigma_w = estimate(everyone)
    if math.isnan(sigma_v):
        raise ValueError("no command repeats in the log: sigma needs a grid policy's repeats")
    rng = np.random.default_rng(seed)
    draws = np.array([estimate(rng.integers(0, len(ivs), len(ivs))) for _ in range(boot)])

    def ci(col: int) -> list[float]:
        x = draws[:, col][np.isfinite(draws[:, col])]
        return [float(np.percentile(x, 2.5)), float(np.percentile(x, 97.5))]

    j = int(np.argmin(np.abs(LAG_GRID_S - lag)))
    scale = _robot_scales(session, ivs, speed[:, j], omega[:, j], rng, boot)
    return {
        "lag_s": lag,
        "lag_s_ci": ci(0),
        "sigma_v": sigma_v,
        "sigma_v_ci": ci(1),
        "sigma_omega": sigma_w,
        "sigma_omega_ci": ci(2),
        "intervals": len(ivs),
        "commands": len(set(keys)),
        "dropped": dropped,
        "scale": scale,
        "model": "first-order lag; per-interval Gaussian velocity noise; per-robot speed and "
        "turn multipliers on F_s (docs/deploy.md)",
    }


def fish_forward(model: Any) -> ForwardModel:
    """The F_s a motion model's fish swims by: the data-driven model's own, the tracked
    model's robot's, a tail-beat model's named ``dynamics_weights`` or else the shipped fit
    (P1's scenarios command the same CPG fish)."""
    robot = getattr(model, "robot", None)
    forward = getattr(robot if robot is not None else model, "forward", None)
    return forward if forward is not None else default_forward_model()


def _robot_scales(
    session: Session,
    ivs: list[_Interval],
    speed: np.ndarray,
    omega: np.ndarray,
    rng: np.random.Generator,
    boot: int,
) -> dict[str, dict[str, Any]]:
    """Each commanded robot's (speed, turn) multipliers on F_s: the least-squares ratio of
    its fitted steady velocities ([I] m/s, rad/s, at the estimated lag) to what F_s (the
    session's scenario's, else the shipped one) and its stated factors give for the same
    commands, with a percentile bootstrap interval over its intervals."""
    scen = session.header.get("scenario")
    scenario = from_dict(ScenarioConfig, scen, "session header") if scen else ScenarioConfig()
    forward = fish_forward(build_model(scenario.robots, scenario.dt))
    f = torch.tensor([iv.key[0] for iv in ivs], dtype=torch.float32)
    b = torch.rad2deg(torch.tensor([iv.key[1] for iv in ivs], dtype=torch.float32))
    with torch.no_grad():
        pred = forward(f, b).double().numpy()  # [I, 2] nominal F_s (v, omega)
    pred = pred * np.array([iv.factors for iv in ivs])
    fit = np.stack([speed, omega], 1)
    robots = np.array([iv.robot for iv in ivs])

    def ratio(rows: np.ndarray) -> np.ndarray:
        den = (pred[rows] ** 2).sum(0)
        return np.where(den > 0, (fit[rows] * pred[rows]).sum(0) / np.maximum(den, 1e-12), np.nan)

    out: dict[str, dict[str, Any]] = {}
    for rid in sorted(set(robots.tolist())):
        rows = np.flatnonzero(robots == rid)
        est = ratio(rows)
        draws = np.array([ratio(rng.choice(rows, len(rows))) for _ in range(boot)])
        lo, hi = np.nanpercentile(draws, 2.5, 0), np.nanpercentile(draws, 97.5, 0)
        out[str(rid)] = {
            "speed": float(est[0]),
            "speed_ci": [float(lo[0]), float(hi[0])],
            "turn": float(est[1]),
            "turn_ci": [float(lo[1]), float(hi[1])],
            "intervals": int(len(rows)),
        }
    return out


__all__ = ["LAG_GRID_S", "identify"]
