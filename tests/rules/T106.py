"""T106: 30 samples missing from the 100 Hz force stream."""

FAULT = "raw_gap"
