"""V104: the orientation quaternion scaled by 1.03 (repairable drift)."""

FAULT = "quaternion_scale"
