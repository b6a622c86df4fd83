"""Each optional extra of pyproject.toml: installed versions inside the declared ranges, and
the entry points the project uses from it importable and working (skipped where the extra is
not installed). A range that admits a version the code cannot use fails here, where the
newest allowed version is installed (mpe2 1.2 dropped simple_tag_v3)."""

from __future__ import annotations

import importlib
import importlib.util
import sys
import tomllib
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[2]
EXTRAS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]


def _benchmark():
    spec = importlib.util.spec_from_file_location(
        "env_throughput", ROOT / "benchmarks" / "env_throughput.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look themselves up there
    spec.loader.exec_module(module)
    return module


def _bench() -> None:
    bench = _benchmark()
    assert bench.mpe2_simple_tag().__name__ in ("mpe2.simple_tag_v4", "mpe2.simple_tag_v3")
    for case in (bench.mpe2_case(), bench.vmas_case(2)):  # the benchmark's own arguments
        step = case()
        for _ in range(3):
            step()


def _torchrl() -> None:
    trl = importlib.import_module("shoal.env.torchrl")
    check_env_specs = importlib.import_module("torchrl.envs.utils").check_env_specs
    importlib.import_module("tensordict").TensorDict  # noqa: B018
    check_env_specs(trl.make_torchrl_env("p2", num_envs=4, seed=0, max_steps=5))


def _benchmarl() -> None:
    bm = importlib.import_module("shoal.env.benchmarl")
    importlib.import_module("benchmarl.experiment").Experiment  # noqa: B018
    task = bm.ShoalTask.P2.get_from_yaml()
    importlib.import_module("torchrl.envs.utils").check_env_specs(
        task.get_env_fun(num_envs=2, continuous_actions=True, seed=0, device="cpu")()
    )


def _deploy() -> None:
    importlib.import_module("onnx").helper  # noqa: B018
    importlib.import_module("onnxruntime").InferenceSession  # noqa: B018
    importlib.import_module("serial").Serial  # noqa: B018
    importlib.import_module("cobs.cobs").encode  # noqa: B018


def _ray() -> None:
    ray = importlib.import_module("ray")  # what shoal.bench's Ray backend calls
    for name in ("init", "is_initialized", "remote", "wait", "get", "cancel", "shutdown"):
        assert callable(getattr(ray, name)), name
    assert issubclass(ray.exceptions.RayTaskError, Exception)


def _vision() -> None:
    cv2 = importlib.import_module("cv2")  # what shoal.deploy.vision calls
    aruco = cv2.aruco
    for name in ("ArucoDetector", "DetectorParameters", "getPredefinedDictionary",
                 "generateImageMarker"):  # fmt: skip
        assert callable(getattr(aruco, name)), name
    for name in ("findHomography", "getPerspectiveTransform", "warpPerspective", "VideoCapture"):
        assert callable(getattr(cv2, name)), name


def _dev() -> None:
    importlib.import_module("pytest").main  # noqa: B018
    importlib.import_module("importlinter")
    importlib.import_module("hypothesis").given  # noqa: B018
    importlib.import_module("ruff").find_ruff_bin  # noqa: B018


ENTRY_POINTS: dict[str, Callable[[], None]] = {
    "bench": _bench,
    "torchrl": _torchrl,
    "benchmarl": _benchmarl,
    "deploy": _deploy,
    "ray": _ray,
    "vision": _vision,
    "dev": _dev,
}


def test_every_extra_has_its_entry_points_checked():
    assert set(ENTRY_POINTS) == set(EXTRAS), "add the new extra's entry points to ENTRY_POINTS"


@pytest.mark.parametrize("extra", sorted(EXTRAS))
def test_extra(extra):
    missing, outside = [], []
    for line in EXTRAS[extra]:
        req = Requirement(line)
        try:
            version = metadata.version(req.name)
        except metadata.PackageNotFoundError:
            missing.append(req.name)
            continue
        if not req.specifier.contains(version, prereleases=True):
            outside.append(f"{req.name} {version} (declared {req.specifier})")
    if missing:
        pytest.skip(f"extra [{extra}] not installed (missing {', '.join(missing)})")
    assert not outside, f"[{extra}]: installed outside the declared range: {outside}"
    ENTRY_POINTS[extra]()


def test_mpe2_simple_tag_falls_back_to_v3(monkeypatch):
    if importlib.util.find_spec("mpe2") is None:
        pytest.skip("mpe2 (extra [bench]) not installed")
    bench = _benchmark()
    monkeypatch.setitem(sys.modules, "mpe2.simple_tag_v4", None)  # as if mpe2 were 1.1
    if importlib.util.find_spec("mpe2.simple_tag_v3") is not None:
        assert bench.mpe2_simple_tag().__name__ == "mpe2.simple_tag_v3"
    else:
        with pytest.raises(ImportError, match="neither simple_tag_v4 nor simple_tag_v3"):
            bench.mpe2_simple_tag()
