"""Fit the data-driven dynamics F_s: (f, b) -> (v, omega) to motion trials (docs/robot.md).

The fit and its leave-one-out check run as one batched computation: model 0 sees every
point, model g (g = 1..G) sees all but the g-th distinct command (f, b), all trained together
by one optimiser (Adam is per-parameter, so the models stay independent). Repeated trials of
one command are left out together, so duplicated rows cannot make the check look better than
it is, and a fit needs at least MIN_POINTS distinct commands.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from matplotlib.figure import Figure

from shoal.checkpoint import atomic_write
from shoal.robot.dynamics import DynamicsNet, ForwardModel

REQUIRED_COLUMNS = ("f_hz", "b_deg", "v", "omega")
MIN_ROWS = 6
MIN_POINTS = 6  # distinct (f, b) commands: fewer cannot pin down a surface over the box
# Sane ranges for a trial of a CPG-driven fish; values outside are almost surely unit mistakes.
SANE = {"f_hz": (0.05, 5.0), "b_deg": (-90.0, 90.0), "v": (-3.0, 3.0), "omega": (-10.0, 10.0)}


class DataError(ValueError):
    """A user data file is unusable; the message names the file and the row."""


@dataclass
class Trials:
    """Motion trials: f [P] Hz, b [P] deg, v [P] m/s, omega [P] rad/s."""

    f_hz: torch.Tensor
    b_deg: torch.Tensor
    v: torch.Tensor
    omega: torch.Tensor

    def __len__(self) -> int:
        return int(self.f_hz.shape[0])

    def groups(self) -> torch.Tensor:
        """Group index [P] long of each row: rows with the same command (f, b) share one,
        numbered in order of first appearance (so distinct rows are 0..P-1)."""
        index: dict[tuple[float, float], int] = {}
        keys = zip(self.f_hz.tolist(), self.b_deg.tolist(), strict=True)
        return torch.tensor([index.setdefault(k, len(index)) for k in keys], dtype=torch.long)

    @property
    def n_points(self) -> int:
        """Number of distinct commands (f, b)."""
        return int(self.groups().max()) + 1 if len(self) else 0


def load_trials(path: str | Path) -> Trials:
    """Read and validate a trials CSV with columns f_hz, b_deg, v, omega.

    Raises DataError naming the file and the (1-based, header = row 1) row on: a missing
    file or column, a non-numeric or non-finite value, a value outside SANE, or fewer than
    MIN_ROWS rows.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read ({exc})") from exc
    if not rows:
        raise DataError(f"{path}: empty file, expected a header {','.join(REQUIRED_COLUMNS)}")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise DataError(
            f"{path}: row 1 (header): missing column(s) {', '.join(missing)}; "
            f"expected {','.join(REQUIRED_COLUMNS)}"
        )
    idx = {c: header.index(c) for c in REQUIRED_COLUMNS}
    cols: dict[str, list[float]] = {c: [] for c in REQUIRED_COLUMNS}
    for n, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        for c in REQUIRED_COLUMNS:
            if idx[c] >= len(row):
                raise DataError(f"{path}: row {n}: missing value for column {c}")
            cell = row[idx[c]].strip()
            try:
                value = float(cell)
            except ValueError:
                raise DataError(f"{path}: row {n}: column {c}: {cell!r} is not a number") from None
            if not math.isfinite(value):
                raise DataError(f"{path}: row {n}: column {c}: value {cell!r} is not finite")
            lo, hi = SANE[c]
            if not lo <= value <= hi:
                raise DataError(
                    f"{path}: row {n}: column {c}: {value} is outside the sane range [{lo}, {hi}]"
                )
            cols[c].append(value)
    if len(cols["f_hz"]) < MIN_ROWS:
        raise DataError(f"{path}: {len(cols['f_hz'])} data rows, at least {MIN_ROWS} are needed")
    t = {c: torch.tensor(v, dtype=torch.float32) for c, v in cols.items()}
    trials = Trials(t["f_hz"], t["b_deg"], t["v"], t["omega"])
    _check_points(trials, str(path))
    return trials


def _check_points(trials: Trials, source: str) -> None:
    n = trials.n_points
    if n < MIN_POINTS:
        raise DataError(
            f"{source}: {len(trials)} data rows but only {n} distinct (f_hz, b_deg) "
            f"command(s); at least {MIN_POINTS} distinct commands are needed"
        )


@dataclass
class FitResult:
    """A fitted F_s and its error figures (m/s and rad/s)."""

    net: DynamicsNet  # one model (index 0 of the batch)
    hidden: int
    seed: int
    rmse_v: float
    rmse_omega: float
    loo_rmse_v: float
    loo_rmse_omega: float
    pred: torch.Tensor  # [P, 2] in-sample predictions
    loo_pred: torch.Tensor  # [P, 2] leave-one-out predictions

    def report(self, trials: Trials) -> dict:
        """The JSON report: error figures and one record per point."""
        points = [
            {
                "f_hz": float(trials.f_hz[k]),
                "b_deg": float(trials.b_deg[k]),
                "v": float(trials.v[k]),
                "omega": float(trials.omega[k]),
                "v_pred": float(self.pred[k, 0]),
                "omega_pred": float(self.pred[k, 1]),
                "v_loo": float(self.loo_pred[k, 0]),
                "omega_loo": float(self.loo_pred[k, 1]),
            }
            for k in range(len(trials))
        ]
        return {
            "rmse_v": self.rmse_v,
            "rmse_omega": self.rmse_omega,
            "loo_rmse_v": self.loo_rmse_v,
            "loo_rmse_omega": self.loo_rmse_omega,
            "hidden": self.hidden,
            "seed": self.seed,
            "points": points,
        }


def fit_dynamics(
    trials: Trials,
    hidden: int = 16,
    iters: int = 3000,
    lr: float = 1e-2,
    weight_decay: float = 3e-5,
    seed: int = 0,
    leave_one_out: bool = True,
) -> FitResult:
    """Fit F_s (and, batched alongside, one leave-one-out refit per distinct command (f, b),
    leaving out every trial of it). Deterministic for a seed.

    Raises ValueError for ``hidden`` or ``iters`` < 1 and DataError for fewer than
    MIN_POINTS distinct commands.
    """
    for name, value in (("hidden", hidden), ("iters", iters)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    _check_points(trials, "trials")
    torch.manual_seed(seed)
    P = len(trials)
    group = trials.groups()  # [P]
    G = int(group.max()) + 1
    M = 1 + (G if leave_one_out else 0)
    net = DynamicsNet(n_models=M, hidden=hidden, seed=seed)
    x = DynamicsNet.normalise(trials.f_hz, trials.b_deg)[None].expand(M, P, 2).contiguous()
    y = torch.stack([trials.v, trials.omega], dim=-1)  # [P, 2]
    mask = torch.ones(M, P)
    if leave_one_out:  # model g + 1 never sees a trial of command g
        mask[1:] -= (group[None] == torch.arange(G)[:, None]).float()
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=iters, eta_min=lr * 0.01)
    scale = net.out_scale
    for _ in range(iters):
        opt.zero_grad(set_to_none=True)
        err = ((net(x) - y[None]) / scale) ** 2  # [M, P, 2]
        loss = ((err.sum(-1) * mask).sum(-1) / mask.sum(-1)).sum()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        out = net(x)  # [M, P, 2]
    pred = out[0]
    loo_pred = out[1 + group, torch.arange(P)] if leave_one_out else pred
    rmse = ((pred - y) ** 2).mean(0).sqrt()
    loo = ((loo_pred - y) ** 2).mean(0).sqrt()
    single = DynamicsNet(n_models=1, hidden=hidden)
    single.load_state_dict(
        {k: v[:1].clone() for k, v in net.state_dict().items() if k != "out_scale"}
        | {"out_scale": net.out_scale}
    )
    return FitResult(
        single,
        hidden,
        seed,
        float(rmse[0]),
        float(rmse[1]),
        float(loo[0]),
        float(loo[1]),
        pred,
        loo_pred,
    )


def save_weights(result: FitResult, path: str | Path) -> None:
    """Write the fitted network atomically (temp file + os.replace), loadable weights-only."""
    blob = {
        "state_dict": result.net.state_dict(),
        "hidden": result.hidden,
        "seed": result.seed,
        "format": 1,
    }
    atomic_write(path, lambda tmp: torch.save(blob, tmp))


def plot_fit(result: FitResult, trials: Trials, path: str | Path) -> None:
    """Fitted v and omega surfaces over the command box, against the data points."""
    model = ForwardModel(result.net)
    f = torch.linspace(float(trials.f_hz.min()), float(trials.f_hz.max()), 40)
    b = torch.linspace(float(trials.b_deg.min()), float(trials.b_deg.max()), 61)
    ff, bb = torch.meshgrid(f, b, indexing="ij")
    vw = model(ff, bb)
    fig = Figure(figsize=(12, 5))
    for k, (name, unit) in enumerate((("v", "m/s"), ("omega", "rad/s"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.plot_surface(
            bb.numpy(), ff.numpy(), vw[..., k].numpy(), cmap="viridis", alpha=0.6, linewidth=0
        )
        data = trials.v if k == 0 else trials.omega
        ax.scatter(
            trials.b_deg.numpy(),
            trials.f_hz.numpy(),
            data.numpy(),
            color="crimson",
            s=25,
            depthshade=False,
            label="measured",
        )
        ax.set_xlabel("bias b (deg)")
        ax.set_ylabel("frequency f (Hz)")
        ax.set_zlabel(f"{name} ({unit})")
        rm = result.rmse_v if k == 0 else result.rmse_omega
        lo = result.loo_rmse_v if k == 0 else result.loo_rmse_omega
        ax.set_title(f"F_s: {name}  (RMSE {rm:.4f}, LOO {lo:.4f} {unit})")
        ax.legend(loc="upper left")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
