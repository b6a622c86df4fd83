"""shoal: cooperative pursuit for teams of CPG-driven robotic sharks."""

__version__ = "0.1.0"
