"""V102: a joint past its limit over a few frames."""

FAULT = "out_of_range"
