"""M103: task_variant pick_banana."""

FAULT = "metadata_not_allowed"
