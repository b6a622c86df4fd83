"""Learning curves (PNG): success (or any metric) against training episodes or wall-clock time.

One or several curves, each with a shaded interval when its rows carry one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from shoal.viz.common import new_figure, save_figure

__all__ = ["plot_crossplay", "plot_learning_curve", "plot_panels"]


def _interval(rows: Sequence[Mapping[str, Any]], y: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(lo [R], hi [R]) of ``y`` from every row's ``{y}_lo``/``{y}_hi`` or ``{y}_ci``, else None."""
    if all(f"{y}_lo" in r and f"{y}_hi" in r for r in rows):
        return (
            np.array([float(r[f"{y}_lo"]) for r in rows]),
            np.array([float(r[f"{y}_hi"]) for r in rows]),
        )
    if all(f"{y}_ci" in r for r in rows):
        ci = np.array([[float(v) for v in r[f"{y}_ci"]] for r in rows])
        return ci[:, 0], ci[:, 1]
    return None


def plot_learning_curve(
    rows: Sequence[Mapping[str, Any]] | Mapping[str, Sequence[Mapping[str, Any]]],
    path: str | Path,
    x: str = "episodes",
    y: str = "success_rate",
    title: str | None = None,
    xlabel: str | None = None,
    ylabel: str | None = None,
    ylim: tuple[float, float] | None = None,
    dpi: int = 120,
) -> Path:
    """Save a learning curve as a PNG and return its path.

    rows: a list of dicts (e.g. evaluation rows with keys ``episodes``, ``wall_s``,
    ``success_rate``, ``success_rate_lo``, ``success_rate_hi``), or a dict name -> such a list
    for several curves (one legend entry each). The curve is ``y`` against ``x`` (sorted by x;
    rows lacking either key are skipped); a shaded band is drawn when every row of a curve
    has ``{y}_lo`` and ``{y}_hi`` (or a pair ``{y}_ci``). ``x="wall_s"`` gives success against
    wall-clock seconds. Rates (y ending in ``_rate``) get y limits [0, 1] unless ``ylim`` is
    given. Raises ValueError when no curve has a point.
    """
    if isinstance(rows, Mapping):
        curves = {str(k): list(v) for k, v in rows.items()}
    else:
        curves = {"": list(rows)}
    cleaned: dict[str, list[Mapping[str, Any]]] = {}
    for name, rs in curves.items():
        for r in rs:
            if not isinstance(r, Mapping):
                raise ValueError(f"learning-curve rows must be dicts, got {type(r).__name__}")
        keep = [r for r in rs if r.get(x) is not None and r.get(y) is not None]
        if keep:
            cleaned[name] = sorted(keep, key=lambda r: float(r[x]))
    if not cleaned:
        raise ValueError(f"no learning-curve points: no row has both {x!r} and {y!r}")
    fig = new_figure((6.4, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    for n, (name, rs) in enumerate(cleaned.items()):
        color = f"C{n % 10}"
        xs = np.array([float(r[x]) for r in rs])
        ys = np.array([float(r[y]) for r in rs])
        ax.plot(xs, ys, "-o", color=color, ms=3.5, lw=1.8, label=name or None)
        band = _interval(rs, y)
        if band is not None:
            ax.fill_between(xs, band[0], band[1], color=color, alpha=0.2, lw=0)
    pretty = {
        "episodes": "training episodes",
        "wall_s": "wall-clock time (s)",
        "success_rate": "capture success rate",
    }
    ax.set_xlabel(xlabel or pretty.get(x, x))
    ax.set_ylabel(ylabel or pretty.get(y, y))
    if ylim is not None:
        ax.set_ylim(*ylim)
    elif y.endswith("_rate"):
        ax.set_ylim(-0.02, 1.02)
    ax.grid(True, alpha=0.3)
    if any(cleaned):
        ax.legend(fontsize=9, loc="best")
    if title:
        ax.set_title(title)
    out = save_figure(fig, path, dpi, bbox_inches="tight")
    return out


def plot_crossplay(
    matrix: Sequence[Sequence[float | None]],
    rows: Sequence[str],
    cols: Sequence[str],
    path: str | Path,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Save a cross-play heat-map (capture rate of pursuer generation i against evader
    generation j, in [0, 1]; None for a cell not played) as a PNG and return its path."""
    m = np.array([[np.nan if v is None else float(v) for v in r] for r in matrix], dtype=float)
    if m.shape != (len(rows), len(cols)) or m.size == 0:
        raise ValueError(f"cross-play matrix {m.shape} does not match {len(rows)} x {len(cols)}")
    fig = new_figure((1.6 + 1.1 * len(cols), 1.4 + 0.7 * len(rows)))
    ax = fig.add_subplot(1, 1, 1)
    im = ax.imshow(m, vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            if np.isfinite(m[i, j]):
                color = "black" if m[i, j] > 0.6 else "white"
                ax.text(j, i, f"{m[i, j]:.0%}", ha="center", va="center", color=color, fontsize=9)
    ax.set_xticks(range(len(cols)), labels=list(cols), rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(rows)), labels=list(rows), fontsize=8)
    ax.set_xlabel("evader")
    ax.set_ylabel("pursuers")
    fig.colorbar(im, ax=ax, label="capture rate")
    if title:
        ax.set_title(title)
    return save_figure(fig, path, dpi, bbox_inches="tight")


def plot_panels(
    panels: Sequence[tuple[str, Mapping[str, Sequence[Mapping[str, Any]]]]],
    path: str | Path,
    x: str,
    y: str = "value",
    xlabel: str | None = None,
    title: str | None = None,
    dpi: int = 120,
    dodge: float = 0.08,
    markers: bool = True,
) -> Path:
    """Save side-by-side panels of ``y`` against ``x`` (e.g. a metric against team size) as a
    PNG and return its path.

    panels: (y-axis label, {curve name: rows}) per panel; each row a dict with ``x``, ``y``
    and, for an error bar, ``{y}_lo`` and ``{y}_hi`` (a row without them gets none).
    Rows whose ``y`` is None are skipped. With ``markers`` (a few x values, such as team
    sizes) x ticks are the x values that occur and the curves are drawn a little apart
    around them (``dodge`` x units per curve); without, plain lines (long curves). A panel
    whose label contains "rate" gets y limits [0, 1]. Raises ValueError when no panel has a
    point.
    """
    if not panels or not any(
        r.get(y) is not None for _, curves in panels for rs in curves.values() for r in rs
    ):
        raise ValueError(f"no points to plot: no row has {y!r}")
    fig = new_figure((4.6 * len(panels), 3.8))
    fig.subplots_adjust(wspace=0.38)
    names = list(dict.fromkeys(name for _, curves in panels for name in curves))
    # curves side by side at each x (a small dodge), so equal values stay readable
    shift = {name: dodge * (k - (len(names) - 1) / 2) for k, name in enumerate(names)}
    for k, (label, curves) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        ticks: set[float] = set()
        for name, rs in curves.items():
            keep = sorted((r for r in rs if r.get(y) is not None), key=lambda r: float(r[x]))
            if not keep:
                continue
            xs = np.array([float(r[x]) for r in keep])
            ys = np.array([float(r[y]) for r in keep])
            ticks.update(xs.tolist())
            color = f"C{names.index(name) % 10}"

            # a point without an interval (one seed) gets no bar
            lo, hi = (
                np.array([float(r[y] if r.get(key) is None else r[key]) for r in keep])
                for key in (f"{y}_lo", f"{y}_hi")
            )
            err = np.stack([ys - lo, hi - ys]).clip(min=0.0)
            if markers:
                ax.errorbar(
                    xs + shift[name], ys, yerr=err, fmt="-o", color=color, ms=4, lw=1.8,
                    capsize=3, label=name,
                )  # fmt: skip
            else:
                ax.plot(xs, ys, "-", color=color, lw=1.2, label=name)
        if markers:
            ax.set_xticks(sorted(ticks))
        ax.set_xlabel(xlabel or x)
        ax.set_ylabel(label)
        if "rate" in label:
            ax.set_ylim(-0.02, 1.02)
        ax.grid(True, alpha=0.3)
        if k == 0 or not markers:  # long curves: each panel has its own
            ax.legend(fontsize=7 if not markers else 9, loc="best")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, dpi, bbox_inches="tight")
