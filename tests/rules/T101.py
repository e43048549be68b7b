"""T101: one timestamp before its predecessor."""

FAULT = "not_increasing"
