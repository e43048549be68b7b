"""F104: the gripper action one frame shorter than the timestamps."""

FAULT = "unequal_length"
