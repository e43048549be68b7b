"""Annotations: success labels and sub-task segments kept as per-episode sidecars
(``annotations/<episode_id>.json``), machine proposals, Label Studio round trips and
inter-annotator agreement. See docs/annotations.md."""
