"""M102: metadata without operator_id."""

FAULT = "metadata_missing"
