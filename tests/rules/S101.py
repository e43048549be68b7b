"""S101: no gripper action at all."""

FAULT = "missing_key"
