"""The contract's typed model: the frozen dataclasses (``Contract``, ``KeySpec`` ...), its
normalised form (``to_dict``) and its canonical hash."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import yaml

from democli.contract.defaults import DEFAULTS

DTYPES = ("uint8", "uint16", "int8", "int16", "int32", "int64", "float16", "float32", "float64", "bool")
KINDS = ("continuous", "binary", "discrete")
ACTION_TYPES = ("delta", "absolute")
SEVERITIES = ("error", "warning", "info", "off")
NORMALIZE_POLICIES = ("mean_std", "min_max", "quantile", "none")


@dataclass(frozen=True)
class Quaternion:
    start: int
    stop: int
    order: str  # "xyzw" or "wxyz"


@dataclass(frozen=True)
class KeySpec:
    name: str
    group: str  # "observations" or "actions"
    shape: tuple[int, ...]
    dtype: str
    units: str | None = None
    frame: str | None = None
    range: tuple[float, float] | None = None  # the envelope [low, high] over every dimension
    camera: str | None = None
    quaternion: Quaternion | None = None
    kind: str = DEFAULTS["key.kind"]
    action_type: str | None = None
    source: str | None = None
    names: tuple[str, ...] | None = None
    description: str | None = None
    ranges: tuple[tuple[float, float], ...] | None = None  # per dimension of the last axis, when declared so

    @property
    def path(self) -> str:
        return f"{self.group}/{self.name}"

    def bounds(self, width: int) -> tuple[Any, Any]:
        """(low, high) as float64 arrays over the ``width`` flattened dimensions of a frame: a
        per-dimension range repeats along the leading axes, one pair fills every dimension."""
        import numpy as np

        if self.range is None:
            raise ValueError(f"{self.path} declares no range")
        if self.ranges is None:
            return np.full(width, self.range[0]), np.full(width, self.range[1])
        pairs = np.asarray(self.ranges, dtype=np.float64)
        reps = max(1, width // len(pairs))
        return np.tile(pairs[:, 0], reps), np.tile(pairs[:, 1], reps)

    @property
    def is_image(self) -> bool:
        """Camera streams: colour H×W×C uint8 or depth H×W; their pixels are read only with --deep."""
        if self.camera is not None:
            return True
        return len(self.shape) == 3 and self.shape[-1] in (1, 3, 4) and self.dtype == "uint8"


@dataclass(frozen=True)
class PositionRef:
    key: str
    start: int
    stop: int

    def __str__(self) -> str:
        return f"{self.key}[{self.start}:{self.stop}]"


@dataclass(frozen=True)
class SuccessCriterion:
    """What ``annotate auto`` proposes as success, from the data alone (docs/annotations.md)."""

    gripper: str | None = None  # binary action key, 1 open (None: the only binary action)
    open_at_end: bool = DEFAULTS[
        "annotation.success.open_at_end"
    ]  # released in the last frame, after closing at least once
    region: tuple[PositionRef, tuple[float, ...], tuple[float, ...]] | None = None  # last position in a box
    load: tuple[str, int, float] | None = None  # (raw stream, axis, min change) held through transport

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"gripper": self.gripper, "open_at_end": self.open_at_end}
        if self.region is not None:
            d["region"] = {"position": str(self.region[0]), "min": list(self.region[1]), "max": list(self.region[2])}
        if self.load is not None:
            d["load"] = {"stream": self.load[0], "axis": self.load[1], "min": self.load[2]}
        return d


@dataclass(frozen=True)
class AnnotationSpec:
    min_agreement: float = DEFAULTS["annotation.min_agreement"]
    boundary_tolerance_frames: int = DEFAULTS["annotation.boundary_tolerance_frames"]
    subtasks: tuple[str, ...] = DEFAULTS["annotation.subtasks"]
    success: SuccessCriterion = field(default_factory=SuccessCriterion)

    def to_dict(self) -> dict[str, Any]:
        return {
            "min_agreement": self.min_agreement,
            "boundary_tolerance_frames": self.boundary_tolerance_frames,
            "subtasks": list(self.subtasks),
            "success": self.success.to_dict(),
        }


@dataclass(frozen=True)
class Contract:
    name: str
    version: str
    control_hz: float
    observations: dict[str, KeySpec]
    actions: dict[str, KeySpec]
    robot: dict[str, Any] = field(default_factory=dict)
    duration_min: float | None = None
    duration_max: float | None = None
    max_gap_periods: float = DEFAULTS["timestamps.max_gap_periods"]
    max_sync_skew_ms: float = DEFAULTS["timestamps.max_sync_skew_ms"]
    cameras: dict[str, dict[str, Any]] = field(default_factory=dict)
    metadata_required: tuple[str, ...] = ()
    metadata_allowed: dict[str, tuple[Any, ...]] = field(default_factory=dict)
    metadata_language: str | None = None
    positions: tuple[PositionRef, ...] = ()
    max_pause_s: float = DEFAULTS["quality.max_pause_s"]
    max_jerk: float = DEFAULTS["quality.max_jerk"]
    max_frame_drop: float = DEFAULTS["quality.max_frame_drop"]
    saturation_fraction: float = DEFAULTS["quality.saturation_fraction"]
    min_operator_success: float = DEFAULTS["quality.min_operator_success"]
    max_duration_variance: float = DEFAULTS["quality.max_duration_variance"]
    camera_quality: dict[str, float] = field(default_factory=dict)  # quality.cameras: the C rules' thresholds
    coverage_axes: tuple[str, ...] = ()
    min_per_cell: int = DEFAULTS["coverage.min_per_cell"]
    split: dict[str, Any] = field(default_factory=dict)
    normalize_default: str = DEFAULTS["normalize.default"]
    normalize_keys: dict[str, str] = field(default_factory=dict)
    export: dict[str, Any] = field(default_factory=dict)
    rules: dict[str, str] = field(default_factory=dict)
    card: dict[str, Any] = field(default_factory=dict)
    annotation: "AnnotationSpec | None" = None
    path: str | None = field(default=None, compare=False)
    lines: dict[str, int] = field(default_factory=dict, compare=False, repr=False)

    @cached_property
    def keys(self) -> dict[str, KeySpec]:
        """Every declared key by its dataset path (``observations/x``, ``actions/y``)."""
        out = {spec.path: spec for spec in self.observations.values()}
        out.update({spec.path: spec for spec in self.actions.values()})
        return out

    def line_of(self, dotted: str) -> int | None:
        return self.lines.get(dotted)

    def to_dict(self) -> dict[str, Any]:
        """The normalised form: every field with defaults applied, in the reference order."""

        def key_dict(spec: KeySpec) -> dict[str, Any]:
            d: dict[str, Any] = {"shape": list(spec.shape), "dtype": spec.dtype}
            for name in ("units", "frame", "camera", "source", "description"):
                value = getattr(spec, name)
                if value is not None:
                    d[name] = value
            if spec.ranges is not None:
                d["range"] = [list(r) for r in spec.ranges]
            elif spec.range is not None:
                d["range"] = list(spec.range)
            if spec.quaternion is not None:
                d["quaternion"] = {
                    "slice": [spec.quaternion.start, spec.quaternion.stop],
                    "order": spec.quaternion.order,
                }
            if not spec.is_image:
                d["kind"] = spec.kind
            if spec.action_type is not None:
                d["action_type"] = spec.action_type
            if spec.names is not None:
                d["names"] = list(spec.names)
            return d

        out = {
            "contract": self.name,
            "version": self.version,
            "robot": dict(self.robot),
            "control_hz": self.control_hz,
            "duration_s": {"min": self.duration_min, "max": self.duration_max},
            "timestamps": {"max_gap_periods": self.max_gap_periods, "max_sync_skew_ms": self.max_sync_skew_ms},
            "cameras": {k: dict(v) for k, v in self.cameras.items()},
            "observations": {k: key_dict(v) for k, v in self.observations.items()},
            "actions": {k: key_dict(v) for k, v in self.actions.items()},
            "metadata": {
                "required": list(self.metadata_required),
                "allowed": {k: list(v) for k, v in self.metadata_allowed.items()},
                "language": self.metadata_language,
            },
            "quality": {
                "position": [str(p) for p in self.positions],
                "max_pause_s": self.max_pause_s,
                "max_jerk": self.max_jerk,
                "max_frame_drop": self.max_frame_drop,
                "saturation_fraction": self.saturation_fraction,
                "min_operator_success": self.min_operator_success,
                "max_duration_variance": self.max_duration_variance,
                **({"cameras": dict(self.camera_quality)} if self.camera_quality else {}),
            },
            "coverage": {"axes": list(self.coverage_axes), "min_per_cell": self.min_per_cell},
            "split": self.split,
            "normalize": {"default": self.normalize_default, "keys": dict(self.normalize_keys)},
            "export": self.export,
            "rules": dict(self.rules),
            "card": dict(self.card),
        }
        if self.annotation is not None:  # only when declared: older contracts keep their hash
            out["annotation"] = self.annotation.to_dict()
        return out

    @cached_property
    def sha256(self) -> str:
        """Hash of the normalised form, so comments, key order and spelling of defaults don't matter.

        Computed once: every episode's result cache key carries it."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), ensure_ascii=False)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def info(self) -> dict[str, str]:
        return {"name": self.name, "version": self.version, "sha256": self.sha256}

    def dump_yaml(self) -> str:
        return str(
            yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, allow_unicode=True, width=100)
        )
