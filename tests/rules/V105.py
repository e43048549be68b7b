"""V105: the orientation quaternion scaled by 1.5."""

FAULT = "quaternion_invalid"
