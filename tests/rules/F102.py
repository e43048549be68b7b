"""F102: an episode with zero frames."""

FAULT = "empty"
