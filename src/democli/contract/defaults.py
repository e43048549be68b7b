"""Every default of the contract, written once, by the field's dotted path in the YAML: the model's
dataclasses and the schema's loader both read them from here (a field left out of a contract gets
this value; its normalised form, and so its sha256, carries it)."""

from __future__ import annotations

from typing import Any

# annotation.subtasks: the sub-task labels of `annotate` (docs/annotations.md)
SUBTASKS = ("reach", "grasp", "transport", "place")

# quality.cameras: the camera rules' thresholds (checks/cameras.py documents each), with their defaults
CAMERA_DEFAULTS = {
    "video_tolerance_s": 1e-4,
    "max_frozen_s": 1.0,
    "frozen_diff": 1.0,
    "black_luma": 16.0,
    "blank_spread": 2.0,
    "saturated_luma": 245.0,
    "max_camera_skew_ms": None,  # C301; unset: timestamps.max_sync_skew_ms
}

DEFAULTS: dict[str, Any] = {
    "timestamps.max_gap_periods": 2.0,
    "timestamps.max_sync_skew_ms": 15.0,
    "quality.max_pause_s": 3.0,
    "quality.max_jerk": 50.0,
    "quality.max_frame_drop": 0.02,
    "quality.saturation_fraction": 0.05,
    "quality.min_operator_success": 0.8,
    "quality.max_duration_variance": 0.2,
    "coverage.min_per_cell": 1,
    "split.ratios": {"train": 0.8, "val": 0.1, "test": 0.1},
    "split.seed": 0,
    "normalize.default": "mean_std",
    # observations.KEY / actions.KEY
    "key.kind": "continuous",
    "key.quaternion.order": "xyzw",
    "annotation.min_agreement": 0.95,
    "annotation.boundary_tolerance_frames": 5,
    "annotation.subtasks": SUBTASKS,
    "annotation.success.open_at_end": True,
    "annotation.success.load.axis": 0,
}
