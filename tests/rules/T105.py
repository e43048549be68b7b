"""T105: wrist camera capture times 40 ms late over a few frames."""

FAULT = "capture_skew"
