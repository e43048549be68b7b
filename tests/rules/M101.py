"""M101: metadata that is not JSON."""

FAULT = "metadata_invalid"
