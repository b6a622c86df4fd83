"""Overhead-camera tracker: fiducial markers on the robots -> pool poses -> pose packets.

The pool side's first link. A camera looks down on the pool; every robot carries one ArUco
marker (its id says which robot), and four more markers lie at known points of the pool (the
calibration markers). :func:`calibrate` finds those four in a frame and fits the homography
from image pixels to pool metres (the pool frame of the environment: origin at the pool's
centre, x along its length); :class:`Tracker` then detects the robots' markers in every
frame, maps each marker's four corners to the pool, and gives the robot's pose:

* position: the mean of the four mapped corners (m);
* heading psi: the direction of the marker's top edge, left to right (the marker's +x axis is
  glued along the robot's nose; rad, as the environment's);
* a constant-velocity alpha-beta filter per robot smooths both (``alpha`` in (0, 1],
  ``beta`` in [0, 1]; ``alpha`` 1 disables it: the measured pose as it is);
* a robot whose marker is not seen in a frame is left out of that frame's packet, so its last
  pose ages in the runtime and goes stale there (the runtime's watchdog then stops the
  robots); after ``lost_s`` without a fix its filter restarts from the next detection.

``shoal track`` runs it on a camera, a video file or a folder of images and sends the
documented pose packets (docs/wire.md) over UDP; ``shoal track synth`` renders the frames a
camera would see of a simulated episode (:func:`render_overhead`: markers drawn at the robots'
poses under a perspective view, with blur and sensor noise), with the true poses beside them,
so the whole chain can be tested without a camera. User documentation: docs/deploy.md,
"Overhead tracker". Needs OpenCV (the ``vision`` extra: ``pip install 'shoal[vision]'``).
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from shoal.deploy.wire import RobotPose
from shoal.make import make_env

CORNER_INSET_M = 0.15  # the calibration markers' centres, this far inside each pool corner
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def cv2_module() -> Any:
    """OpenCV, or an ImportError that names the extra to install."""
    try:
        import cv2  # noqa: PLC0415 (optional dependency)
    except ImportError:
        raise ImportError(
            "the overhead tracker needs OpenCV: pip install 'shoal[vision]' "
            "(opencv-python-headless)"
        ) from None
    if not hasattr(cv2, "aruco"):
        raise ImportError("this OpenCV build has no aruco module; install opencv-python-headless")
    return cv2


@dataclass(frozen=True)
class MarkerLayout:
    """Which marker is which robot, and where the calibration markers lie.

    dictionary: an OpenCV ArUco dictionary name (e.g. ``DICT_4X4_50``); robots: marker id ->
    robot id (the wire id); side_m: the printed side of every marker's black square (m);
    corners: calibration marker id -> its centre in the pool frame (x, y m)."""

    robots: dict[int, int]
    corners: dict[int, tuple[float, float]]
    dictionary: str = "DICT_4X4_50"
    side_m: float = 0.12

    def __post_init__(self) -> None:
        if not self.robots:
            raise ValueError("marker layout: no robot markers")
        if len(self.corners) < 4:
            raise ValueError(
                f"marker layout: {len(self.corners)} calibration markers; four are needed"
            )
        shared = set(self.robots) & set(self.corners)
        if shared:
            raise ValueError(f"marker layout: id {min(shared)} is both a robot and a corner")
        if len(set(self.robots.values())) != len(self.robots):
            raise ValueError("marker layout: two markers name the same robot")
        if not (math.isfinite(self.side_m) and self.side_m > 0):
            raise ValueError(f"marker layout: side_m must be > 0, got {self.side_m}")

    @classmethod
    def default(cls, n_robots: int, pool: tuple[float, float]) -> MarkerLayout:
        """Robots 0..n-1 carry markers 0..n-1; markers 46-49 mark the pool's corners
        (``CORNER_INSET_M`` inside them), counter-clockwise from (-x, -y)."""
        hx, hy = pool[0] / 2 - CORNER_INSET_M, pool[1] / 2 - CORNER_INSET_M
        pts = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
        return cls(
            robots={k: k for k in range(n_robots)},
            corners={46 + k: p for k, p in enumerate(pts)},
        )

    def to_dict(self) -> dict[str, Any]:
        """The YAML form (``shoal track --layout``)."""
        return {
            "dictionary": self.dictionary,
            "side_m": self.side_m,
            "robots": {int(k): int(v) for k, v in self.robots.items()},
            "corners": {int(k): [float(x), float(y)] for k, (x, y) in self.corners.items()},
        }

    @classmethod
    def from_dict(cls, data: Any, source: str = "layout") -> MarkerLayout:
        """Inverse of :meth:`to_dict` (ValueError naming what is wrong)."""
        if not isinstance(data, dict):
            raise ValueError(f"{source}: expected a mapping with robots and corners")
        unknown = set(data) - {"dictionary", "side_m", "robots", "corners"}
        if unknown:
            raise ValueError(f"{source}: unknown key {sorted(unknown)[0]!r}")
        try:
            robots = {int(k): int(v) for k, v in dict(data["robots"]).items()}
            corners = {int(k): (float(p[0]), float(p[1])) for k, p in dict(data["corners"]).items()}
            return cls(
                robots=robots,
                corners=corners,
                dictionary=str(data.get("dictionary", "DICT_4X4_50")),
                side_m=float(data.get("side_m", 0.12)),
            )
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"{source}: robots and corners are needed ({exc})") from None


def _dictionary(name: str) -> Any:
    cv2 = cv2_module()
    code = getattr(cv2.aruco, name, None)
    if not name.startswith("DICT_") or code is None:
        raise ValueError(f"unknown ArUco dictionary {name!r} (e.g. DICT_4X4_50)")
    return cv2.aruco.getPredefinedDictionary(code)


@functools.lru_cache(maxsize=8)
def _detector(dictionary: str) -> Any:
    """One ArUco detector per dictionary (sub-pixel corners), built once, not per frame."""
    cv2 = cv2_module()
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(_dictionary(dictionary), params)


def detect(gray: np.ndarray, layout: MarkerLayout) -> dict[int, np.ndarray]:
    """Every marker of ``layout``'s dictionary seen in ``gray`` [H, W] uint8: id -> its four
    corners [4, 2] in pixels (top-left, top-right, bottom-right, bottom-left of the marker)."""
    corners, ids, _ = _detector(layout.dictionary).detectMarkers(gray)
    if ids is None:
        return {}
    pairs = zip(ids.ravel(), corners, strict=True)
    return {int(i): c.reshape(4, 2).astype(np.float64) for i, c in pairs}


@dataclass(frozen=True)
class Calibration:
    """The homography from image pixels to pool metres (3 x 3, row-major) and its fit."""

    H: tuple[tuple[float, ...], ...]
    rms_m: float  # the calibration markers' mapped sides against the printed side (RMS, m)

    def to_pool(self, px: np.ndarray) -> np.ndarray:
        """Pixels [K, 2] -> pool metres [K, 2]."""
        H = np.asarray(self.H, dtype=np.float64)
        p = np.concatenate([px, np.ones((px.shape[0], 1))], 1) @ H.T
        return p[:, :2] / p[:, 2:3]

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (``shoal track calibrate`` writes it)."""
        return {"H": [list(r) for r in self.H], "rms_m": self.rms_m}

    @classmethod
    def from_dict(cls, data: Any, source: str = "calibration") -> Calibration:
        """Inverse of :meth:`to_dict`."""
        try:
            H = np.asarray(data["H"], dtype=np.float64)
            rms = float(data.get("rms_m", float("nan")))
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{source}: expected {{'H': 3 x 3 numbers}}") from None
        if H.shape != (3, 3) or not np.all(np.isfinite(H)):
            raise ValueError(f"{source}: H must be 3 x 3 finite numbers")
        return cls(H=tuple(tuple(float(v) for v in r) for r in H), rms_m=rms)


# a calibration whose markers' mapped sides differ from the printed side by more than this
# share (RMS) is refused: the layout does not describe the image
MAX_SIDE_ERROR = 0.1


def calibrate(gray: np.ndarray, layout: MarkerLayout) -> Calibration:
    """The pixel -> pool homography from the calibration markers seen in one frame
    (ValueError naming the missing ones when fewer than four are seen, or when the mapped
    markers' sides disagree with ``side_m``: ``rms_m`` is that residual, m)."""
    cv2 = cv2_module()
    seen = detect(gray, layout)
    found = [k for k in layout.corners if k in seen]
    if len(found) < 4:
        missing = sorted(set(layout.corners) - set(found))
        raise ValueError(
            f"calibration: {len(found)} of the calibration markers seen; missing ids {missing}"
        )
    px = np.stack([seen[k].mean(0) for k in found])
    pool = np.array([layout.corners[k] for k in found], dtype=np.float64)
    H, _ = cv2.findHomography(px, pool, 0)
    if H is None:
        raise ValueError("calibration: the calibration markers are degenerate (collinear?)")
    cal = Calibration(H=tuple(tuple(float(v) for v in r) for r in H), rms_m=0.0)
    # the residual, independent of the fit (four centres are fitted exactly): each marker's
    # four corners mapped into the pool, their sides against the printed side
    sides = []
    for k in found:
        c = cal.to_pool(seen[k])
        sides += [float(np.linalg.norm(c[(i + 1) % 4] - c[i])) for i in range(4)]
    rms = float(np.sqrt(np.mean((np.asarray(sides) - layout.side_m) ** 2)))
    if rms > MAX_SIDE_ERROR * layout.side_m:
        raise ValueError(
            f"calibration: the calibration markers' sides map to {min(sides):.3f}-"
            f"{max(sides):.3f} m against the printed {layout.side_m} m: the layout's marker "
            "positions do not match the image (ids swapped, a wrong layout file?)"
        )
    return Calibration(H=cal.H, rms_m=rms)


def marker_pose(corners_m: np.ndarray) -> tuple[float, float, float]:
    """A marker's four corners in the pool frame [4, 2] (m; its top-left, top-right,
    bottom-right, bottom-left) -> (x m, y m, psi rad): the centre and the top edge's
    direction (averaged with the bottom edge's)."""
    x, y = corners_m.mean(0)
    edge = (corners_m[1] - corners_m[0]) + (corners_m[2] - corners_m[3])
    return float(x), float(y), float(math.atan2(edge[1], edge[0]))


@dataclass
class _Track:
    x: np.ndarray  # [3]: x, y, psi (psi unwrapped)
    v: np.ndarray  # [3]: their rates (per s)
    t: float


@dataclass
class Tracker:
    """Poses of the robots of ``layout`` frame after frame (see the module docstring)."""

    layout: MarkerLayout
    calibration: Calibration
    alpha: float = 0.85
    beta: float = 0.3
    lost_s: float = 0.5
    tracks: dict[int, _Track] = field(default_factory=dict)
    frames: int = 0
    fixes: dict[int, int] = field(default_factory=dict)  # robot id -> frames it was seen

    def __post_init__(self) -> None:
        if not (0.0 < self.alpha <= 1.0 and 0.0 <= self.beta <= 1.0):
            raise ValueError(
                "tracker: alpha must lie in (0, 1] (1: no filter; 0 would freeze every track "
                "on its prediction) and beta in [0, 1]"
            )

    def update(self, gray: np.ndarray, t_s: float) -> list[RobotPose]:
        """The robots seen in ``gray`` at time ``t_s`` (s), filtered: one :class:`RobotPose`
        (wire id, x, y, psi wrapped to [-pi, pi), quality 255) per robot seen, by id."""
        self.frames += 1
        seen = detect(gray, self.layout)
        out = []
        for mid, rid in sorted(self.layout.robots.items(), key=lambda kv: kv[1]):
            if mid not in seen:
                continue
            z = np.array(marker_pose(self.calibration.to_pool(seen[mid])))
            self.fixes[rid] = self.fixes.get(rid, 0) + 1
            tr = self.tracks.get(rid)
            if tr is not None and t_s <= tr.t:
                continue  # a frame no newer than the track's last: it would divide by ~0
            if tr is None or t_s - tr.t > self.lost_s or self.alpha >= 1.0:
                tr = _Track(x=z.copy(), v=np.zeros(3), t=t_s)
            else:
                dt = t_s - tr.t
                pred = tr.x + tr.v * dt
                z[2] = pred[2] + math.remainder(z[2] - pred[2], 2 * math.pi)  # nearest turn
                r = z - pred
                tr = _Track(x=pred + self.alpha * r, v=tr.v + self.beta * r / dt, t=t_s)
            self.tracks[rid] = tr
            psi = math.remainder(float(tr.x[2]), 2 * math.pi)
            out.append(RobotPose(rid, float(tr.x[0]), float(tr.x[1]), psi, 255))
        return out


# -- frames: a camera, a video file, a folder of images -----------------------------------------


def frames(source: str, rate_hz: float | None = None) -> Iterator[tuple[float, np.ndarray]]:
    """(t_s, gray [H, W] uint8) of every frame of ``source``: a camera index (``"0"``; t from
    the monotonic clock), a video file (t from the frame number and its rate, or
    ``rate_hz``) or a folder of images (sorted by name; t = k / ``rate_hz``, default 20)."""
    cv2 = cv2_module()
    path = Path(source)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise ValueError(f"{source}: no images ({', '.join(IMAGE_SUFFIXES)})")
        hz = rate_hz or 20.0
        for k, f in enumerate(files):
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise ValueError(f"{f}: not a readable image")
            yield k / hz, img
        return
    camera = source.isdigit()
    if not camera and not path.is_file():
        raise ValueError(f"{source}: not a camera index, a video file or an image folder")
    cap = cv2.VideoCapture(int(source) if camera else str(path))
    if not cap.isOpened():
        raise ValueError(f"{source}: cannot open it as a {'camera' if camera else 'video'}")
    hz = rate_hz or cap.get(cv2.CAP_PROP_FPS) or 20.0
    t0, k = time.monotonic(), 0
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                return
            gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            yield (time.monotonic() - t0) if camera else k / hz, gray
            k += 1
    finally:
        cap.release()


# -- synthetic overhead frames ----------------------------------------------------------------


@dataclass(frozen=True)
class OverheadCamera:
    """A synthetic camera over the pool: ``size`` (W, H) px, and where the pool's corners land
    in the image (a slight keystone: the camera is not exactly overhead)."""

    pool: tuple[float, float] = (5.0, 4.0)
    size: tuple[int, int] = (1280, 1024)
    margin_px: int = 60
    keystone_px: int = 40  # how much narrower the far (top) edge is, each side
    blur_px: float = 0.8
    noise: float = 3.0  # sensor noise, grey levels (sd)

    def pool_to_px(self) -> np.ndarray:
        """The true homography pool metres -> pixels (3 x 3)."""
        cv2 = cv2_module()
        W, H = self.size
        hx, hy = self.pool[0] / 2, self.pool[1] / 2
        m, k = self.margin_px, self.keystone_px
        pool = np.float32([[-hx, hy], [hx, hy], [hx, -hy], [-hx, -hy]])
        px = np.float32([[m + k, m], [W - m - k, m], [W - m, H - m], [m, H - m]])
        return cv2.getPerspectiveTransform(pool, px).astype(np.float64)


def _marker_image(dictionary: Any, mid: int, px: int = 60) -> np.ndarray:
    """Marker ``mid`` with a white quiet zone of one module each side: [px', px'] uint8."""
    cv2 = cv2_module()
    img = cv2.aruco.generateImageMarker(dictionary, mid, px)
    q = px // (dictionary.markerSize + 2)
    return cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)


def _square(x: float, y: float, psi: float, side: float) -> np.ndarray:
    """The four corners [4, 2] (m) of a square of ``side`` centred at (x, y), its top edge
    along psi: top-left, top-right, bottom-right, bottom-left as the marker image's."""
    u = np.array([math.cos(psi), math.sin(psi)]) * side / 2  # the marker's +x (right)
    v = np.array([-math.sin(psi), math.cos(psi)]) * side / 2  # the marker's up
    c = np.array([x, y])
    return np.stack([c - u + v, c + u + v, c + u - v, c - u - v])


def render_overhead(
    poses: np.ndarray,
    robot_ids: Sequence[int],
    layout: MarkerLayout,
    camera: OverheadCamera = OverheadCamera(),
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """What ``camera`` sees: the pool, the calibration markers and one marker on every robot
    at ``poses`` [N, 3] (x m, y m, psi rad; ``robot_ids[k]`` is row k's wire id), with blur
    and noise. Returns gray [H, W] uint8."""
    cv2 = cv2_module()
    rng = rng or np.random.default_rng(0)
    W, H = camera.size
    T = camera.pool_to_px()
    img = np.full((H, W), 90, np.float32)  # the floor around the pool
    hx, hy = camera.pool[0] / 2, camera.pool[1] / 2
    outline = cv2.perspectiveTransform(
        np.float64([[[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]]), T
    )[0]
    cv2.fillConvexPoly(img, outline.astype(np.int32), 150)  # the water
    dictionary = _dictionary(layout.dictionary)
    by_robot = {rid: mid for mid, rid in layout.robots.items()}
    items = [(mid, (cx, cy, 0.0)) for mid, (cx, cy) in layout.corners.items()]
    for k, rid in enumerate(robot_ids):
        if rid in by_robot:
            x, y, psi = (float(v) for v in poses[k])
            cv2.circle(  # the fish's body under its marker, a darker blob
                img,
                tuple(int(v) for v in cv2.perspectiveTransform(np.float64([[[x, y]]]), T)[0, 0]),
                int(0.18 * (W - 2 * camera.margin_px) / camera.pool[0]),
                110,
                -1,
            )
            items.append((by_robot[rid], (x, y, psi)))
    for mid, (x, y, psi) in items:
        mark = _marker_image(dictionary, mid).astype(np.float32)
        n = mark.shape[0]
        q = n // (dictionary.markerSize + 4)  # the quiet zone, in pixels of the image
        side = layout.side_m * n / (n - 2 * q)  # the padded square's side (m)
        dst = cv2.perspectiveTransform(_square(x, y, psi, side)[None], T)[0]
        x0, y0 = np.floor(dst.min(0)).astype(int) - 2
        x1, y1 = np.ceil(dst.max(0)).astype(int) + 2
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if x1 <= x0 or y1 <= y0:
            continue
        src = np.float32([[0, 0], [n, 0], [n, n], [0, n]])
        M = cv2.getPerspectiveTransform(src, np.float32(dst - [x0, y0]))
        size = (x1 - x0, y1 - y0)
        warped = cv2.warpPerspective(mark, M, size, flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.ones_like(mark), M, size, flags=cv2.INTER_LINEAR)
        roi = img[y0:y1, x0:x1]
        roi[:] = roi * (1 - mask) + warped * mask
    if camera.blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), camera.blur_px)
    img += rng.normal(0.0, camera.noise, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


class CameraTracker:
    """A synthetic camera and the tracker in one callable, for the virtual robots' pose feed
    (``VirtualRobots(camera=...)``): ``(t_s, poses [N, 3], wire ids) -> RobotPose list``, the
    poses as the tracker recovers them from a rendered frame. Calibrates on its first frame;
    the layout gives marker k to the k-th wire id unless ``layout`` is given."""

    def __init__(
        self, camera: OverheadCamera, layout: MarkerLayout | None = None, seed: int = 0
    ) -> None:
        self.camera = camera
        self.layout = layout
        self.rng = np.random.default_rng(seed)
        self.tracker: Tracker | None = None
        self.frames = 0

    def __call__(self, t_s: float, poses: Any, ids: list[int]) -> list[RobotPose]:
        """The tracked poses of the robots ``ids`` (slot order) truly at ``poses`` [N, 3]."""
        if self.layout is None:
            base = MarkerLayout.default(len(ids), self.camera.pool)
            self.layout = MarkerLayout(
                robots={k: rid for k, rid in enumerate(ids)},
                corners=base.corners,
                side_m=base.side_m,
            )
        pose = np.asarray(poses, dtype=np.float64)
        gray = render_overhead(pose, ids, self.layout, self.camera, self.rng)
        if self.tracker is None:
            self.tracker = Tracker(self.layout, calibrate(gray, self.layout))
        self.frames += 1
        return self.tracker.update(gray, t_s)


# -- the commands' pipelines (``shoal track synth`` / ``calibrate`` / ``run``) -------------------


def simulate_poses(
    scenario: Any, seed: int, pursuers: str, evader: str, rate_hz: float, seconds: float
) -> np.ndarray:
    """One simulated episode's poses [T, N, 3] sampled at ``rate_hz`` for ``seconds``: the
    scripted teams play it at the scenario's decision rate and the poses in between are
    interpolated (linearly, heading along the shorter turn)."""
    env = make_env(scenario, num_envs=1, evader=evader, pursuers=pursuers)
    env.reset(seed=seed)
    dt = float(env.cfg.dt)
    steps = max(1, math.ceil(seconds / dt))
    decisions = [env.pose[0].clone().numpy()]
    for _ in range(steps):
        _, _, term, trunc, info = env.step(None)
        done = bool((term | trunc)[0])
        decisions.append((info["pose"][0] if done else env.pose[0]).clone().numpy())
        if done:
            break
    P = np.asarray(decisions, dtype=np.float64)
    t = np.arange(0.0, (len(P) - 1) * dt + 1e-9, 1.0 / rate_hz)
    k = np.minimum((t / dt).astype(int), len(P) - 2)
    s = (t / dt - k)[:, None]
    a, b = P[k], P[k + 1]
    turn = np.remainder(b[..., 2] - a[..., 2] + math.pi, 2 * math.pi) - math.pi
    xy = a[..., :2] + s[..., None] * (b[..., :2] - a[..., :2])
    psi = a[..., 2] + s * turn
    return np.concatenate([xy, psi[..., None]], -1)[: max(1, int(seconds * rate_hz))]


def write_synthetic(
    out: str | Path,
    poses: np.ndarray,
    rate_hz: float,
    layout: MarkerLayout,
    camera: OverheadCamera = OverheadCamera(),
    seed: int = 0,
) -> dict[str, Any]:
    """Render ``poses`` [T, N, 3] (robot k has wire id k) as ``out/frame_<k>.png``, with
    ``out/truth.csv`` (t_s, id, x, y, psi) and ``out/layout.yaml``; returns a summary."""
    cv2 = cv2_module()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    ids = list(range(poses.shape[1]))
    rows = ["t_s,id,x,y,psi"]
    for k, pose in enumerate(poses):
        cv2.imwrite(
            str(out / f"frame_{k:05d}.png"), render_overhead(pose, ids, layout, camera, rng)
        )
        rows += [
            f"{k / rate_hz:.6f},{i},{x:.6f},{y:.6f},{p:.6f}" for i, (x, y, p) in enumerate(pose)
        ]
    (out / "truth.csv").write_text("\n".join(rows) + "\n")
    (out / "layout.yaml").write_text(yaml.safe_dump(layout.to_dict(), sort_keys=False))
    return {"frames": int(poses.shape[0]), "robots": len(ids), "rate_hz": rate_hz, "out": str(out)}


def read_truth(path: str | Path) -> dict[float, dict[int, tuple[float, float, float]]]:
    """A truth.csv (t_s, id, x, y, psi) -> {t_s: {id: (x, y, psi)}} (ValueError if malformed)."""
    table: dict[float, dict[int, tuple[float, float, float]]] = {}
    lines = Path(path).read_text().splitlines()
    if not lines or lines[0].replace(" ", "") != "t_s,id,x,y,psi":
        raise ValueError(f"{path}: expected the header t_s,id,x,y,psi")
    for n, line in enumerate(lines[1:], start=2):
        try:
            t, i, x, y, p = line.split(",")
            table.setdefault(round(float(t), 6), {})[int(i)] = (float(x), float(y), float(p))
        except ValueError:
            raise ValueError(f"{path}:{n}: expected five numbers") from None
    return table


def track_source(
    source: str,
    layout: MarkerLayout,
    calibration: Calibration,
    *,
    rate_hz: float | None = None,
    send_to: tuple[str, int] | None = None,
    log: str | Path | None = None,
    truth: str | Path | None = None,
    alpha: float = 0.85,
    beta: float = 0.3,
    max_frames: int | None = None,
) -> dict[str, Any]:
    """Track every frame of ``source`` (see :func:`frames`); send one pose packet per frame
    to ``send_to`` (host, port), write each frame's poses to ``log`` (JSON lines; an existing
    file is refused), and, with ``truth`` (a truth.csv of the same frames), measure the
    errors. Returns the report: frames, fixes per robot, and with truth the median and 95th
    percentile position (m) and heading (deg) errors and the identity swaps (a robot reported
    nearer another robot's true position than 0.2 m from its own)."""
    table = read_truth(truth) if truth is not None else None
    if log is not None and Path(log).exists():
        raise ValueError(f"{log}: exists; a tracker log is never overwritten (name a new file)")
    sender = None
    if send_to is not None:
        from shoal.deploy.link import UdpSender  # noqa: PLC0415 (extra deploy: pyserial)

        sender = UdpSender(send_to[1], send_to[0])
    tracker = Tracker(layout, calibration, alpha=alpha, beta=beta)
    pos_err: list[float] = []
    head_err: list[float] = []
    swaps = matched = 0
    fh = open(log, "x") if log is not None else None  # noqa: SIM115 (closed below)
    try:
        for k, (t_s, gray) in enumerate(frames(source, rate_hz)):
            if max_frames is not None and k >= max_frames:
                break
            robots = tracker.update(gray, t_s)
            if sender is not None:
                sender.send_poses(t_s, robots)
            if fh is not None:
                rows = [[r.id, r.x, r.y, r.heading, r.quality] for r in robots]
                fh.write(json.dumps({"t_s": t_s, "robots": rows}) + "\n")
            true = None if table is None else table.get(round(t_s, 6))
            if true is None:
                continue
            for r in robots:
                if r.id not in true:
                    continue
                x, y, p = true[r.id]
                d = math.hypot(r.x - x, r.y - y)
                pos_err.append(d)
                head_err.append(abs(math.degrees(math.remainder(r.heading - p, 2 * math.pi))))
                matched += 1
                others = [math.hypot(r.x - q[0], r.y - q[1]) for i, q in true.items() if i != r.id]
                if d > 0.2 and others and min(others) < d:
                    swaps += 1
    finally:
        if fh is not None:
            fh.close()
        if sender is not None:
            sender.close()
    report: dict[str, Any] = {
        "frames": tracker.frames,
        "fixes": {int(k): v for k, v in sorted(tracker.fixes.items())},
        "calibration_rms_m": calibration.rms_m,
    }
    if table is not None:
        if not pos_err:
            raise ValueError(f"{truth}: no frame's time matches a tracked frame (rate_hz?)")
        report.update(
            matched=matched,
            position_error_m={
                "median": float(np.median(pos_err)),
                "p95": float(np.percentile(pos_err, 95)),
                "max": float(np.max(pos_err)),
            },
            heading_error_deg={
                "median": float(np.median(head_err)),
                "p95": float(np.percentile(head_err, 95)),
                "max": float(np.max(head_err)),
            },
            identity_swaps=swaps,
        )
    return report


__all__ = [
    "Calibration",
    "CameraTracker",
    "MarkerLayout",
    "OverheadCamera",
    "Tracker",
    "calibrate",
    "cv2_module",
    "detect",
    "frames",
    "marker_pose",
    "read_truth",
    "render_overhead",
    "simulate_poses",
    "track_source",
    "write_synthetic",
]
