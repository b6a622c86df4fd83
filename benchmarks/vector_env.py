"""Vector-env throughput: shoal's Gymnasium vector env against SuperSuit over the PettingZoo
adapter (sub-env steps per second; not a test).

Both give a vectorised single-agent library the same view: one sub-env per pursuer
(parameter sharing), K = E x P sub-envs for E pursuit envs of P pursuers.

Cases
-----
* ``shoal-vec``   ``shoal.env.vector.vector_env("p2", num_envs=E)``: one batched core, SAME_STEP
                  autoreset; E = 1, 16, 256, 4096.
* ``supersuit``   ``supersuit.concat_vec_envs_v1(supersuit.pettingzoo_env_to_vec_env_v1(
                  shoal.env.pettingzoo.parallel_env("p2")), E, num_cpus=0,
                  base_class="gymnasium")``: E copies of the one-env adapter stepped in turn
                  in this process (``num_cpus=0``; worker processes would only add IPC on 2
                  cores); E = 1, 16, 256 (4096 copies take minutes to build: N/A).

Both play discrete actions, the scripted ``flee`` evader inside the env, and random actions
drawn before the timed loop (the same array every step), so the figure is the env's own cost.

Usage::

    python benchmarks/vector_env.py [--seconds 2] [--threads 1] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from shoal.env.pettingzoo import parallel_env
from shoal.env.vector import vector_env


def rate(venv, seconds: float) -> float:
    """Sub-env steps per second over ``seconds`` (after 5 warm-up steps)."""
    venv.reset(seed=0)
    space = (
        getattr(venv, "single_action_space", None) or venv.action_space
    )  # SuperSuit: per sub-env
    acts = np.stack([space.sample() for _ in range(venv.num_envs)])
    for _ in range(5):
        venv.step(acts)
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        venv.step(acts)
        n += 1
    return n * venv.num_envs / (time.perf_counter() - start)


def shoal_vec(E: int):
    return vector_env("p2", num_envs=E, actions="discrete", seed=0)


def supersuit_vec(E: int):
    import supersuit as ss  # noqa: PLC0415 (optional: the case is skipped without it)

    env = ss.pettingzoo_env_to_vec_env_v1(parallel_env("p2", actions="discrete", seed=0))
    return ss.concat_vec_envs_v1(env, E, num_cpus=0, base_class="gymnasium")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for E in (1, 16, 256, 4096):
        ours = rate(shoal_vec(E), args.seconds)
        try:
            theirs = rate(supersuit_vec(E), args.seconds) if E <= 256 else None
        except ImportError:
            theirs = None
        ratio = f"{ours / theirs:.1f}x" if theirs else "N/A"
        rows.append({"num_envs": E, "shoal_vec": ours, "supersuit": theirs})
        print(
            f"E={E:>5} (K={3 * E:>6} sub-envs)  shoal-vec {ours:>12,.0f}/s  "
            f"supersuit {'N/A' if theirs is None else f'{theirs:,.0f}/s':>12}  ratio {ratio}",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"torch": torch.__version__, "threads": args.threads, "rows": rows}, f)


if __name__ == "__main__":
    main()
