"""F101: a file truncated to half its bytes."""

FAULT = "corrupt"
