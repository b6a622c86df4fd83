"""What the ``shoal`` deployment commands call (``deploy``, ``virtual-robot``, ``dry-run``).

The runtime, the virtual robots and the dry run need the ``deploy`` extra (pyserial, cobs,
onnxruntime) as soon as they are imported; this module imports them only when a command
runs, so ``shoal --help`` and every other command work without the extra, and a missing
extra is one clear error (:func:`missing_extra`).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

from shoal.checkpoint import write_json
from shoal.config import ScenarioConfig

EXTRA_MODULES = {"serial": "pyserial", "cobs": "cobs", "onnxruntime": "onnxruntime"}


def missing_extra() -> str | None:
    """None when the deploy extra is installed, else the message that says how to get it."""
    missing = [pkg for mod, pkg in EXTRA_MODULES.items() if importlib.util.find_spec(mod) is None]
    if not missing:
        return None
    return (
        f"the deploy extra is not installed (missing {', '.join(missing)}): "
        "pip install -e '.[deploy]'"
    )


def run_deploy(
    export_dir: str | Path, config: Any, duration_s: float | None = None
) -> dict[str, Any]:
    """``shoal deploy``: run the runtime until the session ends; its summary."""
    from shoal.deploy.runtime import deploy  # noqa: PLC0415  optional extra [deploy]

    return deploy(export_dir, config, duration_s=duration_s)


def run_virtual_robots(
    scenario: ScenarioConfig,
    robots: dict[int, int],
    poses_to: tuple[str, int],
    serial: str,
    *,
    ready: str | Path | None = None,
    result: str | Path | None = None,
    hold_s: float = 0.0,
    duration_s: float | None = None,
    faults: dict[str, float] | None = None,
    plan: dict[str, Any] | None = None,
    **kwargs: Any,
) -> dict[str, Any]:
    """``shoal virtual-robot``: simulate the pool until the episode ends; its result.

    ``ready``: a JSON file written once the robots listen ({"serial": the pty slave path
    for ``serial="pty"``}); ``result``: the episode's figures, written as soon as it ends;
    ``hold_s``: then keep the radio open this long (wall s) or until a signal;
    ``faults``/``plan``: the fields of
    :class:`~shoal.deploy.virtual_robot.Faults` / :class:`~shoal.deploy.virtual_robot.FaultPlan`.
    """
    from shoal.deploy import virtual_robot as vr  # noqa: PLC0415  optional extra [deploy]

    world = vr.VirtualRobots(
        scenario,
        robots,
        poses_to,
        serial,
        faults=vr.Faults(**(faults or {})),
        plan=vr.FaultPlan(**(plan or {})),
        **kwargs,
    )
    if ready is not None:
        write_json(ready, {"serial": world.serial_path, "robots": world.ids})
    finish = None if result is None else (lambda res: write_json(result, res))
    return world.run(duration_s, on_finish=finish, hold_s=hold_s)


def run_dry_run(policy: str | Path, **kwargs: Any) -> dict[str, Any]:
    """``shoal dry-run``: the report of :func:`shoal.deploy.dry_run.dry_run`."""
    from shoal.deploy.dry_run import dry_run  # noqa: PLC0415  optional extra [deploy]

    return dry_run(policy, **kwargs)


def parse_udp(url: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` -> (host, port); ValueError naming the expected form."""
    text = url.removeprefix("udp://")
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{url!r}: expected udp://HOST:PORT, e.g. udp://127.0.0.1:9870")
    return host.strip("[]"), int(port)


def format_scale(scale: dict[int, tuple[float, float]]) -> str:
    """``{1: (0.9, 1.1)}`` -> ``"1=0.9:1.1"``: the ``--scale`` option's text."""
    return ",".join(f"{rid}={sv}:{sw}" for rid, (sv, sw) in sorted(scale.items()))


def parse_scale(text: str) -> dict[int, tuple[float, float]]:
    """``"1=0.9:1.1,3=1.2:1"`` -> {robot id: (speed, turn) multipliers}; ValueError naming
    the bad item."""
    out: dict[int, tuple[float, float]] = {}
    for item in (w.strip() for w in text.split(",") if w.strip()):
        rid, eq, rest = item.partition("=")
        sv, colon, sw = rest.partition(":")
        try:
            if not (eq and colon):
                raise ValueError
            key, pair = int(rid), (float(sv), float(sw))
        except ValueError:
            raise ValueError(f"{item!r}: expected ID=SPEED:TURN, e.g. 1=0.9:1.1") from None
        if key in out:
            raise ValueError(f"robot {key} given twice")
        out[key] = pair
    if not out:
        raise ValueError("expected ID=SPEED:TURN[,ID=SPEED:TURN...]")
    return out


FAULTS = ("none", "feed-loss", "stale-pose", "corrupt-frames", "e-stop", "link-loss")

__all__ = [
    "FAULTS",
    "missing_extra",
    "format_scale",
    "parse_scale",
    "parse_udp",
    "run_deploy",
    "run_dry_run",
    "run_virtual_robots",
]
