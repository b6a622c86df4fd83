"""Run an exported shoal policy on a robot computer with numpy and onnxruntime only.

    python examples/robot_side.py EXPORT_DIR                     # a demo decision
    python examples/robot_side.py EXPORT_DIR --poses poses.npy --out actions.npz

``EXPORT_DIR`` is a ``shoal export RUN --out EXPORT_DIR`` folder (policy.json version 3 and
actor.onnx). Everything this file does is read from policy.json's ``conventions``,
``observation`` and ``action`` sections (docs/deploy.md, "A robot-side policy"): it builds
the team's observations from the robots' poses, runs the ONNX graph, and turns its actions
into the CPG commands (f Hz, b rad) the wire carries. It imports neither shoal nor torch, so
it can be copied to a computer that has neither.

``--poses``: a float array [T, N, 3] (or [N, 3]) of poses, x m, y m, psi rad, in the agent
order of policy.json (pursuers, then the evader); ``--out``: an .npz with ``observations``
[T, n, D], ``actions`` [T, n] or [T, n, A] and ``commands`` [T, n, 2] (f_hz, b_rad).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort

READS_VERSION = 3


def load(export_dir: str | Path) -> tuple[dict, ort.InferenceSession]:
    """policy.json (checked for the format and version this file reads) and the session."""
    export_dir = Path(export_dir)
    manifest = json.loads((export_dir / "policy.json").read_text())
    if manifest.get("format") != "shoal-policy" or manifest.get("version") != READS_VERSION:
        raise SystemExit(
            f"{export_dir}: policy.json is {manifest.get('format')} version "
            f"{manifest.get('version')}; this file reads shoal-policy version {READS_VERSION} "
            "(export again with a current shoal)"
        )
    session = ort.InferenceSession(
        str(export_dir / manifest["onnx"]["file"]), providers=["CPUExecutionProvider"]
    )
    return manifest, session


def wrap(angle: np.ndarray) -> np.ndarray:
    """Angles (rad) to [-pi, pi)."""
    return np.remainder(angle + math.pi, 2 * math.pi) - math.pi


def relative(me: np.ndarray, other: np.ndarray) -> np.ndarray:
    """(dx, dy) in my robot frame, distance, cos and sin of the relative heading [5]."""
    dx, dy = other[0] - me[0], other[1] - me[1]
    c, s = math.cos(me[2]), math.sin(me[2])
    rel = other[2] - me[2]
    return np.array(
        [
            c * dx + s * dy,
            -s * dx + c * dy,
            math.sqrt(dx * dx + dy * dy),
            math.cos(rel),
            math.sin(rel),
        ]
    )


def team_agents(manifest: dict) -> list[int]:
    """The pose rows of the team's agents: pursuers 0..P-1, or the evader (row P)."""
    P = manifest["n_pursuers"]
    return list(range(P)) if manifest["team"]["name"] == "pursuer" else [P]


def local_observation(manifest: dict, poses: np.ndarray, i: int) -> np.ndarray:
    """Robot i's local observation [D] from poses [N, 3]: own pose, the target, the slots."""
    obs_spec = manifest["observation"]
    P, K = manifest["n_pursuers"], obs_spec["n_slots"]
    reach = obs_spec["sensing_range_m"]
    me = poses[i]
    own = [me[0], me[1], math.cos(me[2]), math.sin(me[2])]
    if manifest["team"]["name"] == "pursuer":
        target = relative(me, poses[P])
        seen = 1.0 if not obs_spec["mask_evader"] or target[2] <= reach else 0.0
        target = np.append(target * seen, seen)
        slots, mask = [], []
        for j in range(P):
            if j == i:
                continue
            feat = relative(me, poses[j])
            visible = 1.0 if feat[2] <= reach else 0.0
            slots.append(feat * visible)
            mask.append(visible)
    else:  # the evader: the nearest pursuer (lowest index on ties), every pursuer seen
        feats = [relative(me, poses[j]) for j in range(P)]
        nearest = int(np.argmin([f[2] for f in feats]))
        target = np.append(feats[nearest], 1.0)
        slots, mask = feats, [1.0] * P
    parts = [np.asarray(own), target]
    if K:
        parts += [np.concatenate(slots), np.asarray(mask)]
    return np.concatenate(parts)


def global_observation(manifest: dict, poses: np.ndarray, i: int) -> np.ndarray:
    """Robot i's global observation [3 + 2M]: its pose, distances and bearings to the others."""
    me = poses[i]
    others = [j for j in range(len(poses)) if j != i]
    d = poses[others, :2] - me[:2]
    dist = np.sqrt((d**2).sum(-1))
    bearing = wrap(np.arctan2(d[:, 1], d[:, 0]) - me[2])
    return np.concatenate([[me[0], me[1], wrap(np.array(me[2]))], dist, bearing])


def observations(manifest: dict, poses: np.ndarray) -> np.ndarray:
    """The team's observations [n, D] float32 from the poses [N, 3] of every robot."""
    poses = np.asarray(poses, dtype=np.float64)
    n_robots = manifest["n_pursuers"] + 1
    if poses.shape != (n_robots, 3):
        raise ValueError(f"poses of shape {poses.shape}; policy.json needs ({n_robots}, 3)")
    build = local_observation if manifest["observation"]["kind"] == "local" else global_observation
    obs = np.stack([build(manifest, poses, i) for i in team_agents(manifest)])
    if obs.shape[1] != manifest["observation"]["obs_dim"]:
        raise ValueError(
            f"built {obs.shape[1]} features; policy.json says {manifest['observation']['obs_dim']}"
        )
    return obs.astype(np.float32)


def commands(manifest: dict, actions: np.ndarray) -> np.ndarray:
    """Actions [n] (grid indices) or [n, A] (in [-1, 1]) -> commands [n, 2] (f Hz, b rad)."""
    act = manifest["action"]
    if act["encoding"] == "discrete":
        grid = np.array(
            [[g["f_hz"], g["b_rad"]] for g in sorted(act["grid"], key=lambda g: g["index"])]
        )
        return grid[np.asarray(actions, dtype=np.int64)]
    rule = act["command_rule"]
    a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
    if "axis" in rule:  # a tabulated map (the tracked model's): bilinear interpolation
        axis = np.asarray(rule["axis"])
        K = len(axis)
        pos = (a - axis[0]) / (axis[-1] - axis[0]) * (K - 1)
        i0 = np.clip(np.floor(pos).astype(np.int64), 0, K - 2)
        t = np.clip(pos - i0, 0.0, 1.0)
        out = []
        for name in ("f_hz", "b_rad"):
            tab = np.asarray(rule[name])
            i, j, ti, tj = i0[:, 0], i0[:, 1], t[:, 0], t[:, 1]
            top = tab[i, j] * (1 - tj) + tab[i, j + 1] * tj
            bottom = tab[i + 1, j] * (1 - tj) + tab[i + 1, j + 1] * tj
            out.append(top * (1 - ti) + bottom * ti)
        return np.stack(out, -1)
    f = rule["f_hz"]["offset"] + a @ np.asarray(rule["f_hz"]["gain"])
    b = rule["b_rad"]["offset"] + a @ np.asarray(rule["b_rad"]["gain"])
    return np.stack([f, b], -1)


def decide(manifest: dict, session: ort.InferenceSession, poses: np.ndarray) -> tuple:
    """One decision: (observations [n, D], actions [n] or [n, A], commands [n, 2])."""
    obs = observations(manifest, poses)
    (action,) = session.run(["action"], {"obs": obs[None]})
    return obs, action[0], commands(manifest, action[0])


def demo_poses(manifest: dict) -> np.ndarray:
    """Pursuers on a line at the pool's left, the evader at its centre, facing +x."""
    P = manifest["n_pursuers"]
    half_x, half_y = manifest["pool_m"][0] / 2, manifest["pool_m"][1] / 2
    ys = np.linspace(-0.6 * half_y, 0.6 * half_y, P)
    pursuers = np.stack([np.full(P, -0.6 * half_x), ys, np.zeros(P)], -1)
    return np.concatenate([pursuers, [[0.0, 0.0, 0.0]]])


def main(argv: list[str] | None = None) -> int:
    """The command line: decide for the given poses (or a demo), print or save."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("export_dir")
    parser.add_argument("--poses", help=".npy of poses [T, N, 3] or [N, 3]")
    parser.add_argument("--out", help=".npz with observations, actions and commands")
    args = parser.parse_args(argv)
    manifest, session = load(args.export_dir)
    poses = np.load(args.poses) if args.poses else demo_poses(manifest)
    if poses.ndim == 2:
        poses = poses[None]
    results = [decide(manifest, session, p) for p in poses]
    obs, actions, cmds = (np.stack(r) for r in zip(*results, strict=True))
    if args.out:
        np.savez(args.out, observations=obs, actions=actions, commands=cmds)
        print(f"{len(poses)} decisions -> {args.out}")
    else:
        for k, (f, b) in enumerate(cmds[-1]):
            print(f"{manifest['team']['name']}_{k}: f = {f:.3f} Hz, b = {b:+.3f} rad")
    return 0


if __name__ == "__main__":
    sys.exit(main())
