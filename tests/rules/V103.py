"""V103: delta_ee clipped at +-1 for a fifth of its samples."""

FAULT = "saturation"
