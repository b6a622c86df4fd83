"""The ``shoal`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_BAD_INPUT = 2


def _fail(msg: str) -> int:
    print(f"shoal: error: {msg}", file=sys.stderr)
    return EXIT_BAD_INPUT


def cmd_fit_dynamics(args: argparse.Namespace) -> int:
    from shoal.robot.fit import DataError, fit_dynamics, load_trials, plot_fit, save_weights
    from shoal.robot.models import DEFAULT_TABLE, DEFAULT_WEIGHTS

    data = Path(args.data) if args.data else Path(str(DEFAULT_TABLE))
    try:
        trials = load_trials(data)
    except DataError as exc:
        return _fail(str(exc))
    out = Path(args.out) if args.out else Path(str(DEFAULT_WEIGHTS))
    print(
        f"fitting F_s to {len(trials)} trials from {data} (seed {args.seed}, "
        f"{len(trials)} leave-one-out refits batched alongside)"
    )
    result = fit_dynamics(trials, hidden=args.hidden, iters=args.iters, seed=args.seed)
    rep = result.report(trials)
    print(
        f"{'f_hz':>5} {'b_deg':>6} {'v':>7} {'v_pred':>7} {'v_loo':>7} "
        f"{'omega':>7} {'w_pred':>7} {'w_loo':>7}"
    )
    for p in rep["points"]:
        print(
            f"{p['f_hz']:5.2f} {p['b_deg']:6.1f} {p['v']:7.3f} {p['v_pred']:7.3f} "
            f"{p['v_loo']:7.3f} {p['omega']:7.3f} {p['omega_pred']:7.3f} {p['omega_loo']:7.3f}"
        )
    print(f"in-sample RMSE: v {result.rmse_v:.4f} m/s, omega {result.rmse_omega:.4f} rad/s")
    print(
        f"leave-one-out RMSE: v {result.loo_rmse_v:.4f} m/s, "
        f"omega {result.loo_rmse_omega:.4f} rad/s"
    )
    save_weights(result, out)
    print(f"weights -> {out}")
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(rep, indent=2))
        print(f"report  -> {args.report}")
    if args.plot:
        plot_fit(result, trials, args.plot)
        print(f"plot    -> {args.plot}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="shoal", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("fit-dynamics", help="fit the data-driven dynamics F_s to motion trials")
    p.add_argument("--data", help="CSV with columns f_hz,b_deg,v,omega (default: P2's table)")
    p.add_argument("--out", help="weights file to write (default: the package's shipped weights)")
    p.add_argument("--report", help="JSON report to write")
    p.add_argument("--plot", help="PNG of fitted surfaces against the data")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hidden", type=int, default=16, help="hidden width of the MLP")
    p.add_argument("--iters", type=int, default=3000, help="optimiser iterations")
    p.set_defaults(func=cmd_fit_dynamics)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
