"""wsl-gym: a Gymnasium environment for learning what a robot should ask a human to label."""

__version__ = "0.1.0"
