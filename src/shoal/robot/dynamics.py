"""The data-driven dynamics F_s (docs/robot.md): (f Hz, b deg) -> (v m/s, omega rad/s).

:class:`DynamicsNet` is a small MLP with a leading model dimension M, so that many networks
(the leave-one-out refits of :mod:`shoal.robot.fit`) train as one batched computation;
:class:`ForwardModel` is one fitted network, frozen, ready for batched evaluation anywhere in
the package. The shipped fit of P2's table is :data:`DEFAULT_WEIGHTS` (loaded once per process
by :func:`default_forward_model`); the table itself is :data:`DEFAULT_TABLE`.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Any

import torch

# The admissible command box of the CPG (P2): tail-beat frequency f in Hz, bias b in degrees.
F_RANGE_HZ = (0.5, 1.2)
B_RANGE_DEG = (-30.0, 30.0)

DATA_DIR = resources.files("shoal.robot") / "data"
DEFAULT_TABLE = DATA_DIR / "p2_table.csv"  # P2's measured trials: f_hz, b_deg, v, omega
DEFAULT_WEIGHTS = DATA_DIR / "fs_weights.pt"  # the shipped fit of DEFAULT_TABLE


def same_or_broadcast(a: torch.Size, b: torch.Size) -> torch.Size:
    """``torch.broadcast_shapes(a, b)``, without its cost when the shapes are equal (the
    common case on the env's hot path, where the general form costs ~0.1 ms a call)."""
    return a if a == b else torch.broadcast_shapes(a, b)


class DynamicsNet(torch.nn.Module):
    """M independent MLPs 2 -> H -> H -> 2 (tanh), on normalised inputs and outputs.

    Inputs f (Hz) and b (deg) are mapped to [-1, 1] over their admissible ranges; outputs are
    scaled by ``out_scale`` = (m/s, rad/s) so the network works on O(1) numbers.
    """

    def __init__(self, n_models: int = 1, hidden: int = 32, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        sizes = [(2, hidden), (hidden, hidden), (hidden, 2)]
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        for fan_in, fan_out in sizes:
            bound = 1.0 / math.sqrt(fan_in)
            w = (torch.rand(n_models, fan_in, fan_out, generator=g) * 2 - 1) * bound * 1.7
            self.weights.append(torch.nn.Parameter(w))
            self.biases.append(torch.nn.Parameter(torch.zeros(n_models, 1, fan_out)))
        self.register_buffer("out_scale", torch.tensor([0.35, 1.2]))

    @staticmethod
    def normalise(f_hz: torch.Tensor, b_deg: torch.Tensor) -> torch.Tensor:
        """(f Hz, b deg) [...] -> normalised inputs [..., 2] in [-1, 1] over the box."""
        fn = (f_hz - 0.5 * (F_RANGE_HZ[0] + F_RANGE_HZ[1])) / (
            0.5 * (F_RANGE_HZ[1] - F_RANGE_HZ[0])
        )
        bn = b_deg / B_RANGE_DEG[1]
        return torch.stack([fn, bn], dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [M, P, 2] normalised inputs -> [M, P, 2] (v m/s, omega rad/s)."""
        return _mlp(tuple(zip(self.weights, self.biases, strict=True)), self.out_scale, x)


def _mlp(
    layers: tuple[tuple[torch.Tensor, torch.Tensor], ...], out_scale: torch.Tensor, x: torch.Tensor
) -> torch.Tensor:
    """:class:`DynamicsNet`'s maths: ``layers`` ((w [M, in, out], b [M, 1, out]), ...), tanh
    between them, x [M, P, 2] -> [M, P, 2] scaled by ``out_scale`` [2]."""
    h = x
    last = len(layers) - 1
    for k, (w, b) in enumerate(layers):
        h = torch.baddbmm(b, h, w)
        if k < last:
            h = torch.tanh(h)
    return h * out_scale


class ForwardModel:
    """The fitted F_s, ready for batched evaluation anywhere in the package.

    Loads weights written by ``shoal fit-dynamics`` (a weights-only torch file). Evaluation is
    ``(f Hz, b deg) [...] -> (v m/s, omega rad/s) [..., 2]``.
    """

    def __init__(self, net: DynamicsNet) -> None:
        self.net = net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        # the frozen layers as plain tensors: the env calls F_s every step, and at one env the
        # module call and the ParameterList indexing cost as much as the three products.
        # Taken again after a load_state_dict into ``net`` (with assign=True it replaces the
        # parameters), by a bound-method hook so the model pickles and a copy refreshes its
        # own; the motion model's tables derived from F_s are not rebuilt (a new fit is a new
        # model, ``ForwardModel.load``)
        self._layers: tuple[tuple[torch.Tensor, torch.Tensor], ...] = ()
        self._take_layers()
        self.net.register_load_state_dict_post_hook(self._after_load)

    def _take_layers(self) -> None:
        self._layers = tuple(zip(self.net.weights, self.net.biases, strict=True))

    def _after_load(self, module: torch.nn.Module, incompatible_keys: Any) -> None:
        self._take_layers()

    @staticmethod
    def load(path: str | Path | None = None) -> ForwardModel:
        """Load fitted weights (default: the shipped fit of P2's table).

        Raises ValueError naming the file when it is not a shoal dynamics weights file.
        """
        if path is None:
            with resources.as_file(DEFAULT_WEIGHTS) as p:
                return ForwardModel._read(Path(p))
        return ForwardModel._read(Path(path))

    @staticmethod
    def _read(path: Path) -> ForwardModel:
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # corrupt or foreign file
            raise ValueError(f"{path}: not a shoal dynamics weights file ({exc})") from exc
        if not isinstance(blob, dict) or "state_dict" not in blob or "hidden" not in blob:
            raise ValueError(f"{path}: not a shoal dynamics weights file (missing keys)")
        net = DynamicsNet(n_models=1, hidden=int(blob["hidden"]))
        net.load_state_dict(blob["state_dict"])
        return ForwardModel(net)

    def __call__(self, f_hz: torch.Tensor, b_deg: torch.Tensor) -> torch.Tensor:
        """(f Hz, b deg) [...] (broadcast together) -> (v m/s, omega rad/s) [..., 2]."""
        f_hz = torch.as_tensor(f_hz, dtype=torch.float32)
        b_deg = torch.as_tensor(b_deg, dtype=torch.float32)
        shape = same_or_broadcast(f_hz.shape, b_deg.shape)
        h = DynamicsNet.normalise(f_hz.expand(shape), b_deg.expand(shape)).reshape(1, -1, 2)
        scale = self.net.out_scale
        return _mlp(self._layers, scale, h.to(scale.device)).reshape(*shape, 2)


_CACHED: dict[str, ForwardModel] = {}


def default_forward_model() -> ForwardModel:
    """The shipped F_s, loaded once per process."""
    if "default" not in _CACHED:
        _CACHED["default"] = ForwardModel.load()
    return _CACHED["default"]
