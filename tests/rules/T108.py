"""T108: an episode recorded at 30 Hz."""

FAULT = "control_rate"
