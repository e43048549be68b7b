"""Q101: a 3 cm tracking glitch for one frame."""

FAULT = "jerk"
