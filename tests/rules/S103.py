"""S103: joint_positions stored as float64."""

FAULT = "wrong_dtype"
