"""Environment throughput: shoal vs PettingZoo MPE2 and VMAS simple_tag (env-steps per second).

One env-step is one environment advancing one step: a batched step of E envs counts E.
Every case plays random actions and includes drawing them in the timed loop.

Cases
-----
* ``shoal``        ``make_env("p2", num_envs=E)`` (scripted "flee" evader inside ``step``),
                   ``env.sample_actions()``, at E = 1, 256, 4096, under ``torch.no_grad``.
* ``shoal-pz``     the PettingZoo adapter ``shoal.env.pettingzoo.parallel_env(scenario="p2",
                   evader="flee")`` at 1 env, ``action_space(agent).sample()``, reset when
                   ``env.agents`` is empty.
* ``mpe2``         PettingZoo MPE2 ``simple_tag_v4.parallel_env`` (``simple_tag_v3`` before
                   mpe2 1.2, same arguments) with 3 adversaries, 1 good
                   agent, 0 obstacles, continuous actions, a very large ``max_cycles``; 1 env
                   only (MPE2 is not batched; larger sizes are reported as N/A).
* ``vmas``         VMAS ``simple_tag`` with the same teams (num_good_agents=1, num_adversaries=3,
                   num_landmarks=0) on CPU at E = 1, 256, 4096, ``env.get_random_actions()``;
                   horizon ``max_steps`` = p2's (120), done envs are reset as shoal's are.

* ``shoal-torchrl`` the native TorchRL env ``shoal.env.torchrl.make_torchrl_env("p2", E)``
                   (``flee`` evader), ``env.rand_action`` + ``step_and_maybe_reset``, at every
                   E (extra ``torchrl``).
* ``vmas-torchrl`` TorchRL's ``VmasEnv`` over the same ``simple_tag``, stepped the same way.

Every shoal case validates the actions it is given (shape, finite values, grid indices), as
``PursuitEnv.step`` always does.

Ratios: shoal / vmas and shoal-torchrl / vmas-torchrl at equal num_envs, and shoal-pz / mpe2
at 1 env.

Usage::

    python benchmarks/env_throughput.py                # ~3 s per case, ~1.5 min
    python benchmarks/env_throughput.py --quick        # ~0.5 s per case, a smoke run
    python benchmarks/env_throughput.py --seconds 5 --threads 1 --json out.json

Optional dependencies: ``pip install 'shoal[bench,torchrl]'`` (see benchmarks/README.md); a
case whose package is missing is skipped with a note.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib import metadata

import torch

from shoal.env.pettingzoo import parallel_env
from shoal.make import make_env  # names -> policies: the scripted "flee" evader

SIZES = (1, 256, 4096)
P2_MAX_STEPS = 120


@dataclass
class Result:
    case: str
    num_envs: int
    env_steps_per_s: float | None = None  # None: not run (see note)
    batched_steps: int = 0
    seconds: float = 0.0
    note: str = ""
    extra: dict = field(default_factory=dict)


def _time_loop(step: Callable[[], None], seconds: float, warmup: int, min_steps: int):
    """Run ``step`` ``warmup`` times, then time it for ``seconds`` (at least ``min_steps``).

    Returns (batched steps, elapsed seconds).
    """
    for _ in range(warmup):
        step()
    n = 0
    t0 = time.perf_counter()
    while True:
        step()
        n += 1
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds and n >= min_steps:
            return n, elapsed


def _measure(case: str, num_envs: int, build: Callable, args) -> Result:
    """build() -> a zero-argument step function (its setup is not timed).

    The case is timed in ``args.repeats`` windows of ``args.seconds / args.repeats``; the
    reported rate is the best window (the least disturbed by other load on the machine),
    the JSON also keeps every window's rate.
    """
    try:
        step = build()
        windows = []
        with torch.no_grad():
            for i in range(args.repeats):
                warm = args.warmup if i == 0 else 0
                windows.append(_time_loop(step, args.seconds / args.repeats, warm, args.min_steps))
    except ImportError as exc:
        return Result(case, num_envs, note=f"skipped: {exc}")
    except Exception as exc:  # a broken optional case must not sink the others
        if case.startswith("shoal") and case != "shoal-pz":
            raise
        return Result(case, num_envs, note=f"failed: {type(exc).__name__}: {exc}")
    rates = [n * num_envs / t for n, t in windows]
    n = sum(w[0] for w in windows)
    t = sum(w[1] for w in windows)
    return Result(case, num_envs, max(rates), n, t, extra={"window_rates": rates})


# -- the cases ------------------------------------------------------------------------------


def random_parallel_stepper(env) -> Callable[[], None]:
    """One random-action step of a PettingZoo ParallelEnv per call (resets when it ends)."""
    env.reset(seed=0)
    spaces = {a: env.action_space(a) for a in env.possible_agents}
    for i, space in enumerate(spaces.values()):
        space.seed(i)

    def step():
        if not env.agents:
            env.reset()
        env.step({a: spaces[a].sample() for a in env.agents})

    return step


def shoal_case(num_envs: int, evader: str = "flee") -> Callable[[], Callable[[], None]]:
    def build():
        env = make_env("p2", num_envs=num_envs, evader=evader)
        env.reset(seed=0)

        def step():
            env.step(env.sample_actions())

        return step

    return build


def shoal_pz_case() -> Callable[[], Callable[[], None]]:
    def build():
        env = parallel_env(scenario="p2", evader="flee")
        return random_parallel_stepper(env)

    return build


def mpe2_simple_tag():
    """MPE2's simple_tag module: ``simple_tag_v4`` (mpe2 >= 1.2) or ``simple_tag_v3`` (1.1).

    The two take the same arguments for what this benchmark sets. Raises ImportError naming
    the install command when mpe2 (or both versions of the module) is missing.
    """
    try:
        import mpe2  # noqa: F401, PLC0415 - optional extra (bench), may be absent
    except ImportError as exc:
        raise ImportError(f"mpe2 not installed ({exc}); pip install 'shoal[bench]'") from exc
    for name in ("simple_tag_v4", "simple_tag_v3"):
        try:
            return importlib.import_module(f"mpe2.{name}")
        except ImportError:
            continue
    raise ImportError(
        f"mpe2 {_version('mpe2')} has neither simple_tag_v4 nor simple_tag_v3; "
        "pip install 'shoal[bench]' installs a tested version"
    )


def mpe2_case() -> Callable[[], Callable[[], None]]:
    def build():
        simple_tag = mpe2_simple_tag()
        env = simple_tag.parallel_env(
            num_good=1,
            num_adversaries=3,
            num_obstacles=0,
            continuous_actions=True,
            max_cycles=10**9,
        )
        return random_parallel_stepper(env)

    return build


def vmas_case(num_envs: int) -> Callable[[], Callable[[], None]]:
    def build():
        try:
            import vmas  # noqa: PLC0415 - optional extra (bench), may be absent
        except ImportError as exc:
            raise ImportError(f"vmas not installed ({exc}); pip install vmas") from exc

        env = vmas.make_env(
            "simple_tag",
            num_envs=num_envs,
            device="cpu",
            continuous_actions=True,
            max_steps=P2_MAX_STEPS,
            seed=0,
            num_good_agents=1,
            num_adversaries=3,
            num_landmarks=0,
        )
        env.reset()

        def step():
            _, _, dones, _ = env.step(env.get_random_actions())
            if bool(dones.any()):
                if bool(dones.all()):
                    env.reset()
                else:
                    for i in dones.nonzero().flatten().tolist():
                        env.reset_at(i)

        return step

    return build


def torchrl_stepper(env) -> Callable[[], None]:
    """One random-action ``step_and_maybe_reset`` of a TorchRL env per call."""
    env.set_seed(0)
    holder = {"td": env.reset()}

    def step():
        _, holder["td"] = env.step_and_maybe_reset(env.rand_action(holder["td"]))

    return step


def shoal_torchrl_case(num_envs: int) -> Callable[[], Callable[[], None]]:
    def build():
        try:
            from shoal.env import torchrl as shoal_torchrl  # noqa: PLC0415 - optional extra
        except ImportError as exc:
            raise ImportError(
                f"torchrl not installed ({exc}); pip install 'shoal[torchrl]'"
            ) from exc

        return torchrl_stepper(shoal_torchrl.make_torchrl_env("p2", num_envs=num_envs))

    return build


def vmas_torchrl_case(num_envs: int) -> Callable[[], Callable[[], None]]:
    def build():
        try:
            import vmas  # noqa: F401, PLC0415 - optional extra (bench), may be absent
            from torchrl.envs.libs.vmas import VmasEnv  # noqa: PLC0415 - optional extra
        except ImportError as exc:
            raise ImportError(f"vmas or torchrl not installed ({exc})") from exc

        env = VmasEnv(
            "simple_tag",
            num_envs=num_envs,
            device="cpu",
            continuous_actions=True,
            max_steps=P2_MAX_STEPS,
            num_good_agents=1,
            num_adversaries=3,
            num_landmarks=0,
        )
        return torchrl_stepper(env)

    return build


# -- reporting ------------------------------------------------------------------------------


def _version(pkg: str) -> str | None:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return None


def _rate(results: list[Result], case: str, n: int) -> float | None:
    for r in results:
        if r.case == case and r.num_envs == n:
            return r.env_steps_per_s
    return None


def ratios(results: list[Result], sizes) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for n in sizes:
        s, v = _rate(results, "shoal", n), _rate(results, "vmas", n)
        out[f"shoal/vmas@{n}"] = s / v if s and v else None
        s, v = _rate(results, "shoal-torchrl", n), _rate(results, "vmas-torchrl", n)
        if s or v:
            out[f"shoal-torchrl/vmas-torchrl@{n}"] = s / v if s and v else None
    a, m = _rate(results, "shoal-pz", 1), _rate(results, "mpe2", 1)
    out["shoal-pz/mpe2@1"] = a / m if a and m else None
    return out


def _fmt_rate(x: float | None) -> str:
    return "N/A" if x is None else f"{x:,.0f}"


def _fmt_ratio(x: float | None) -> str:
    return "" if x is None else f"{x:.2f}x"


def table_rows(results: list[Result], rat: dict) -> list[list[str]]:
    rows = []
    for r in results:
        key = None
        if r.case == "shoal":
            key = f"shoal/vmas@{r.num_envs}"
        elif r.case == "shoal-pz":
            key = "shoal-pz/mpe2@1"
        elif r.case == "shoal-torchrl":
            key = f"shoal-torchrl/vmas-torchrl@{r.num_envs}"
        ratio = _fmt_ratio(rat.get(key)) if key else ""
        label = {
            "shoal/vmas": "vs VMAS ",
            "shoal-pz/mpe2": "vs MPE2 ",
            "shoal-torchrl/vmas-torchrl": "vs VmasEnv ",
        }
        if ratio and key:
            ratio = label[key.split("@")[0]] + ratio
        rows.append([r.case, str(r.num_envs), _fmt_rate(r.env_steps_per_s), ratio, r.note])
    return rows


def print_table(results: list[Result], rat: dict) -> None:
    header = ["case", "num_envs", "env-steps/s", "ratio", "note"]
    rows = table_rows(results, rat)
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(header)]
    align = ["<", ">", ">", "<", "<"]

    def line(cells):
        return "  ".join(f"{c:{a}{w}}" for c, a, w in zip(cells, align, widths, strict=True))

    print(line(header).rstrip())
    print("  ".join("-" * w for w in widths))
    for row in rows:
        print(line(row).rstrip())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=3.0, help="timed seconds per case (3)")
    p.add_argument("--quick", action="store_true", help="smoke run: 0.5 s per case, 1 warm-up")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps before timing (3)")
    p.add_argument("--min-steps", type=int, default=3, help="timed batched steps at least (3)")
    p.add_argument(
        "--sizes", type=str, default=",".join(map(str, SIZES)), help="batch sizes (1,256,4096)"
    )
    p.add_argument(
        "--repeats", type=int, default=3, help="timing windows per case; the best is kept (3)"
    )
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (1: steady on a small or shared machine; 0: torch's default)",
    )
    p.add_argument(
        "--cases",
        type=str,
        default="shoal,shoal-pz,mpe2,vmas,shoal-torchrl,vmas-torchrl",
        help="comma-separated subset of shoal,shoal-pz,mpe2,vmas,shoal-torchrl,vmas-torchrl,"
        "shoal-random",
    )
    p.add_argument("--json", type=str, default=None, metavar="PATH", help="write results here")
    args = p.parse_args(argv)
    if args.quick:
        args.seconds = min(args.seconds, 0.5)
        args.warmup = 1
        args.min_steps = 1
    args.repeats = max(1, args.repeats)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]

    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
        f"{os.cpu_count()} CPU(s), python {platform.python_version()}; "
        f"{args.seconds:g} s per case in {args.repeats} window(s), best window reported"
    )
    plan: list[tuple[str, int, Callable]] = []
    for n in sizes:
        if "shoal" in cases:
            plan.append(("shoal", n, shoal_case(n)))
        if "shoal-random" in cases:
            plan.append(("shoal-random", n, shoal_case(n, evader="random")))
        if "vmas" in cases:
            plan.append(("vmas", n, vmas_case(n)))
        if "shoal-torchrl" in cases:
            plan.append(("shoal-torchrl", n, shoal_torchrl_case(n)))
        if "vmas-torchrl" in cases:
            plan.append(("vmas-torchrl", n, vmas_torchrl_case(n)))
    if "shoal-pz" in cases:
        plan.append(("shoal-pz", 1, shoal_pz_case()))
    if "mpe2" in cases:
        plan.append(("mpe2", 1, mpe2_case()))

    results: list[Result] = []
    for case, n, build in plan:
        print(f"  running {case} num_envs={n} ...", file=sys.stderr, flush=True)
        results.append(_measure(case, n, build, args))
    if "mpe2" in cases:
        for n in sizes:
            if n != 1:
                results.append(Result("mpe2", n, note="not batched"))
    order = {
        "shoal": 0,
        "shoal-random": 1,
        "vmas": 2,
        "shoal-torchrl": 3,
        "vmas-torchrl": 4,
        "shoal-pz": 5,
        "mpe2": 6,
    }
    results.sort(key=lambda r: (order.get(r.case, 9), r.num_envs))
    rat = ratios(results, sizes)
    print()
    print_table(results, rat)
    print()
    for k, v in rat.items():
        print(f"{k}: {_fmt_ratio(v) or 'N/A'}")

    if args.json:
        blob = {
            "meta": {
                "torch": torch.__version__,
                "threads": torch.get_num_threads(),
                "cpu_count": os.cpu_count(),
                "python": platform.python_version(),
                "platform": platform.platform(),
                "seconds_per_case": args.seconds,
                "repeats": args.repeats,
                "rate": "best window (env-steps/s); window_rates has all",
                "versions": {
                    k: _version(k)
                    for k in ("shoal", "pettingzoo", "mpe2", "vmas", "torchrl", "numpy")
                },
            },
            "results": [asdict(r) for r in results],
            "ratios": rat,
        }
        with open(args.json, "w") as fh:
            json.dump(blob, fh, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
