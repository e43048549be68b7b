"""democli: turn raw robot demonstrations into training-ready datasets."""

__version__ = "0.1.0"
