"""V101: NaN in delta_ee over a few frames."""

FAULT = "nan"
