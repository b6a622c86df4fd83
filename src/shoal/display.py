"""Whether this process can open a GUI window (no imports beyond the standard library, so
the env adapters can list their render modes without loading any drawing code)."""

from __future__ import annotations

import os
import sys

OFFSCREEN_BACKENDS = ("agg", "pdf", "ps", "svg", "cairo", "template")


def display_available() -> bool:
    """Whether a GUI window can be shown: a display on Linux (``DISPLAY`` or
    ``WAYLAND_DISPLAY`` set), always on macOS and Windows, never with an off-screen matplotlib
    backend forced through ``MPLBACKEND``."""
    forced = os.environ.get("MPLBACKEND", "").lower()
    if forced in OFFSCREEN_BACKENDS or forced.startswith("module://"):
        return False
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
