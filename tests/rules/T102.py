"""T102: two consecutive frames lost (a 3-period gap)."""

FAULT = "gap"
