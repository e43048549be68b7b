"""T103: 8% of frames lost, singly."""

FAULT = "frame_drop"
