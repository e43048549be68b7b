"""S102: joint_positions recorded with 6 values instead of 7."""

FAULT = "wrong_shape"
