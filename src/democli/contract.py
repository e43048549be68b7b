"""The observation-action contract: a typed model, a strict loader, a canonical hash.

The loader composes the YAML into nodes first so that every schema error can name the
line it came from, refuses duplicate keys (YAML silently keeps the last one), and
expands aliases under a budget so an alias bomb is refused instead of eating memory.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Literal, overload

import yaml

from democli.errors import ContractError

MAX_CONTRACT_BYTES = 1_000_000
MAX_NODES = 100_000
DTYPES = ("uint8", "uint16", "int8", "int16", "int32", "int64", "float16", "float32", "float64", "bool")
KINDS = ("continuous", "binary", "discrete")
ACTION_TYPES = ("delta", "absolute")
SEVERITIES = ("error", "warning", "info", "off")
NORMALIZE_POLICIES = ("mean_std", "min_max", "quantile", "none")
CODE_RE = re.compile(r"^[FSVTMQCP][0-9]{3}$")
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
KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")
SLICE_RE = re.compile(r"^(?P<key>[A-Za-z_][A-Za-z0-9_.\-]*)(\[(?P<a>\d+):(?P<b>\d+)\])?$")
NAME_HELP = (
    "a contract name starts with a letter or '_' and holds letters, digits, '_', '.', '-' only "
    "(e.g. dataset-2024-05-01)"
)
VERSION_RE = re.compile(r"^\d+\.\d+\.\d+([.\-+][0-9A-Za-z.\-]+)?$")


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
    kind: str = "continuous"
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


SUBTASKS = ("reach", "grasp", "transport", "place")


@dataclass(frozen=True)
class SuccessCriterion:
    """What ``annotate auto`` proposes as success, from the data alone (docs/annotations.md)."""

    gripper: str | None = None  # binary action key, 1 open (None: the only binary action)
    open_at_end: bool = True  # released in the last frame, after closing at least once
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
    min_agreement: float = 0.95
    boundary_tolerance_frames: int = 5
    subtasks: tuple[str, ...] = SUBTASKS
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
    max_gap_periods: float = 2.0
    max_sync_skew_ms: float = 15.0
    cameras: dict[str, dict[str, Any]] = field(default_factory=dict)
    metadata_required: tuple[str, ...] = ()
    metadata_allowed: dict[str, tuple[Any, ...]] = field(default_factory=dict)
    metadata_language: str | None = None
    positions: tuple[PositionRef, ...] = ()
    max_pause_s: float = 3.0
    max_jerk: float = 50.0
    max_frame_drop: float = 0.02
    saturation_fraction: float = 0.05
    min_operator_success: float = 0.8
    max_duration_variance: float = 0.2
    camera_quality: dict[str, float] = field(default_factory=dict)  # quality.cameras: the C rules' thresholds
    coverage_axes: tuple[str, ...] = ()
    min_per_cell: int = 1
    split: dict[str, Any] = field(default_factory=dict)
    normalize_default: str = "mean_std"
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


# --------------------------------------------------------------------------- loading


class _Nodes:
    """Turns composed YAML nodes into Python values, remembering each value's line."""

    def __init__(self, path: str | None):
        self.path = path
        self.lines: dict[str, int] = {}
        self.visited = 0
        self._scalars = yaml.constructor.SafeConstructor()

    def fail(self, message: str, node: yaml.Node | None, dotted: str | None) -> ContractError:
        line = node.start_mark.line + 1 if node is not None else None
        return ContractError(message, path=self.path, line=line, field=dotted or None)

    def value(self, node: yaml.Node, dotted: str) -> Any:
        self.visited += 1
        if self.visited > MAX_NODES:
            raise self.fail(
                f"more than {MAX_NODES} values after expanding aliases; a contract is a short file (alias bomb?)",
                node,
                None,
            )
        self.lines.setdefault(dotted, node.start_mark.line + 1)
        if isinstance(node, yaml.MappingNode):
            out: dict[str, Any] = {}
            for key_node, value_node in node.value:
                if not isinstance(key_node, yaml.ScalarNode):
                    raise self.fail("mapping keys must be plain scalars", key_node, dotted)
                key = self._scalar(key_node, dotted)
                if not isinstance(key, (str, int, float, bool)) or key is None:
                    raise self.fail("mapping keys must be plain scalars", key_node, dotted)
                key = str(key)
                child = f"{dotted}.{key}" if dotted else key
                if key in out:
                    raise self.fail(f"duplicate key {key!r}", key_node, child)
                out[key] = self.value(value_node, child)
            return out
        if isinstance(node, yaml.SequenceNode):
            return [self.value(item, f"{dotted}[{i}]") for i, item in enumerate(node.value)]
        return self._scalar(node, dotted)

    def _scalar(self, node: yaml.Node, dotted: str | None) -> Any:
        try:
            return self._scalars.construct_object(node)
        except yaml.YAMLError as exc:  # an unknown tag (!python/object, !0): never constructed
            problem = getattr(exc, "problem", None) or str(exc)
            raise self.fail(f"cannot read this value: {problem}", node, dotted) from None
        except ValueError:  # Python refuses int() of over 4300 digits: no contract value is that long
            raise self.fail(
                f"a number of {len(str(node.value))} digits; a contract's numbers are short", node, dotted
            ) from None


class _Schema:
    """Checks one parsed mapping against the contract's schema, field by field."""

    def __init__(self, nodes: _Nodes, root_node: yaml.Node):
        self.nodes = nodes
        self.root_node = root_node

    def fail(self, message: str, dotted: str) -> ContractError:
        line = self.nodes.lines.get(dotted)
        if line is None and "." in dotted:
            line = self.nodes.lines.get(dotted.rsplit(".", 1)[0])
        return ContractError(message, path=self.nodes.path, line=line, field=dotted)

    def mapping(
        self, value: Any, dotted: str, allowed: tuple[str, ...] | None, required: tuple[str, ...] = ()
    ) -> dict[str, Any]:
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise self.fail(f"expected a mapping, got {_kind(value)}", dotted)
        if allowed is not None:
            for key in value:
                if key not in allowed:
                    where = f"{dotted}.{key}" if dotted else key
                    raise self.fail(f"unknown key {key!r}; expected one of: {', '.join(allowed)}", where)
        for key in required:
            if key not in value:
                where = f"{dotted}.{key}" if dotted else key
                raise ContractError(
                    "required field is missing",
                    path=self.nodes.path,
                    line=self.nodes.lines.get(dotted, 1) if dotted else None,
                    field=where,
                )
        return value

    @overload
    def number(
        self,
        value: Any,
        dotted: str,
        *,
        positive: bool = ...,
        minimum: float | None = ...,
        maximum: float | None = ...,
        optional: Literal[False] = ...,
    ) -> float: ...

    @overload
    def number(
        self,
        value: Any,
        dotted: str,
        *,
        positive: bool = ...,
        minimum: float | None = ...,
        maximum: float | None = ...,
        optional: bool,
    ) -> float | None: ...

    def number(
        self,
        value: Any,
        dotted: str,
        *,
        positive: bool = False,
        minimum: float | None = None,
        maximum: float | None = None,
        optional: bool = False,
    ) -> float | None:
        if value is None and optional:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(f"expected a number, got {_kind(value)}", dotted)
        if positive and value <= 0:
            raise self.fail(f"must be greater than 0, got {value}", dotted)
        if minimum is not None and value < minimum:
            raise self.fail(f"must be at least {minimum}, got {value}", dotted)
        if maximum is not None and value > maximum:
            raise self.fail(f"must be at most {maximum}, got {value}", dotted)
        return float(value)

    def integer(self, value: Any, dotted: str, minimum: int = 0) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(f"expected a whole number, got {_kind(value)}", dotted)
        if value < minimum:
            raise self.fail(f"must be at least {minimum}, got {value}", dotted)
        return value

    @overload
    def string(
        self,
        value: Any,
        dotted: str,
        *,
        choices: tuple[str, ...] | None = ...,
        optional: Literal[False] = ...,
        pattern: re.Pattern[str] | None = ...,
    ) -> str: ...

    @overload
    def string(
        self,
        value: Any,
        dotted: str,
        *,
        choices: tuple[str, ...] | None = ...,
        optional: bool,
        pattern: re.Pattern[str] | None = ...,
    ) -> str | None: ...

    def string(
        self,
        value: Any,
        dotted: str,
        *,
        choices: tuple[str, ...] | None = None,
        optional: bool = False,
        pattern: re.Pattern[str] | None = None,
    ) -> str | None:
        if value is None and optional:
            return None
        if isinstance(value, (int, float)) and not isinstance(value, bool) and choices is None and pattern is None:
            value = str(value)
        if not isinstance(value, str):
            raise self.fail(f"expected a string, got {_kind(value)}", dotted)
        if choices is not None and value not in choices:
            raise self.fail(f"must be one of {', '.join(choices)}; got {value!r}", dotted)
        if pattern is not None and not pattern.match(value):
            raise self.fail(f"{value!r} is not a valid value here", dotted)
        return value

    def strings(self, value: Any, dotted: str) -> tuple[str, ...]:
        if value is None:
            return ()
        if not isinstance(value, list):
            raise self.fail(f"expected a list, got {_kind(value)}", dotted)
        return tuple(self.string(v, f"{dotted}[{i}]") for i, v in enumerate(value))

    def key_spec(self, name: str, value: Any, group: str) -> KeySpec:
        dotted = f"{group}.{name}"
        if not KEY_RE.match(name):
            raise self.fail("key names may hold letters, digits, '_', '.', '-' only", dotted)
        allowed = (
            "shape",
            "dtype",
            "units",
            "frame",
            "range",
            "camera",
            "quaternion",
            "kind",
            "action_type",
            "source",
            "names",
            "description",
        )
        v = self.mapping(value, dotted, allowed, required=("shape", "dtype"))
        shape = v["shape"]
        if not isinstance(shape, list) or not all(
            isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in shape
        ):
            raise self.fail("shape must be a list of positive whole numbers (per frame)", f"{dotted}.shape")
        dtype = self.string(v["dtype"], f"{dotted}.dtype", choices=DTYPES)
        rng, ranges = self._range(v.get("range"), f"{dotted}.range", shape)
        quat = None
        if v.get("quaternion") is not None:
            q = self.mapping(v["quaternion"], f"{dotted}.quaternion", ("slice", "order"), required=("slice",))
            s = q["slice"]
            if (
                not isinstance(s, list)
                or len(s) != 2
                or not all(isinstance(x, int) for x in s)
                or s[1] - s[0] != 4
                or s[0] < 0
                or s[1] > shape[-1]
            ):
                raise self.fail(
                    f"quaternion slice must be [a, a+4] inside the last dimension ({shape[-1]})",
                    f"{dotted}.quaternion.slice",
                )
            order = self.string(q.get("order", "xyzw"), f"{dotted}.quaternion.order", choices=("xyzw", "wxyz"))
            quat = Quaternion(s[0], s[1], order)
        names = None
        if v.get("names") is not None:
            names = self.strings(v["names"], f"{dotted}.names")
            if len(names) != shape[-1]:
                raise self.fail(
                    f"names has {len(names)} entries but the last dimension is {shape[-1]}", f"{dotted}.names"
                )
        action_type = self.string(v.get("action_type"), f"{dotted}.action_type", choices=ACTION_TYPES, optional=True)
        if action_type is not None and group != "actions":
            raise self.fail("action_type applies to actions only", f"{dotted}.action_type")
        camera = self.string(v.get("camera"), f"{dotted}.camera", optional=True)
        return KeySpec(
            name=name,
            group=group,
            shape=tuple(shape),
            dtype=dtype,
            units=self.string(v.get("units"), f"{dotted}.units", optional=True),
            frame=self.string(v.get("frame"), f"{dotted}.frame", optional=True),
            range=rng,
            ranges=ranges,
            camera=camera,
            quaternion=quat,
            kind=self.string(v.get("kind", "continuous"), f"{dotted}.kind", choices=KINDS),
            action_type=action_type,
            source=self.string(v.get("source"), f"{dotted}.source", optional=True),
            names=names,
            description=self.string(v.get("description"), f"{dotted}.description", optional=True),
        )

    def _pair(self, r: Any, dotted: str) -> tuple[float, float]:
        if not isinstance(r, list) or len(r) != 2:
            raise self.fail("range must be [low, high], or one [low, high] per dimension", dotted)
        lo = self.number(r[0], f"{dotted}[0]")
        hi = self.number(r[1], f"{dotted}[1]")
        if lo >= hi:
            raise self.fail(f"range low {lo} must be below high {hi}", dotted)
        return lo, hi

    def _range(
        self, r: Any, dotted: str, shape: list[int]
    ) -> tuple[tuple[float, float] | None, tuple[tuple[float, float], ...] | None]:
        """``[low, high]`` for every dimension, or ``[[low, high], ...]``, one per dimension of the
        last axis: (the envelope, the per-dimension bounds or None)."""
        if r is None:
            return None, None
        if isinstance(r, list) and r and all(isinstance(x, list) for x in r):
            if len(r) != shape[-1]:
                raise self.fail(f"range has {len(r)} [low, high] pairs but the last dimension is {shape[-1]}", dotted)
            ranges = tuple(self._pair(x, f"{dotted}[{i}]") for i, x in enumerate(r))
            return (min(lo for lo, _ in ranges), max(hi for _, hi in ranges)), ranges
        if isinstance(r, list) and any(isinstance(x, list) for x in r):
            raise self.fail("range must be [low, high], or one [low, high] per dimension", dotted)
        return self._pair(r, dotted), None

    def contract(self, raw: Any, path: str | None) -> Contract:
        top = (
            "contract",
            "version",
            "robot",
            "control_hz",
            "duration_s",
            "timestamps",
            "cameras",
            "observations",
            "actions",
            "metadata",
            "quality",
            "coverage",
            "split",
            "normalize",
            "export",
            "rules",
            "card",
            "annotation",
        )
        if not isinstance(raw, dict):
            raise ContractError(f"a contract is a mapping of fields, got {_kind(raw)}", path=path, line=1)
        d = self.mapping(raw, "", top, required=("contract", "version", "control_hz", "observations", "actions"))
        name = self.string(d["contract"], "contract")
        if not KEY_RE.match(name):
            raise self.fail(f"{name!r} is not a valid name: {NAME_HELP}", "contract")
        version = self.string(d["version"], "version", pattern=VERSION_RE)
        robot = self.mapping(d.get("robot"), "robot", None)
        control_hz = self.number(d["control_hz"], "control_hz", positive=True)

        dur = self.mapping(d.get("duration_s"), "duration_s", ("min", "max"))
        dmin = self.number(dur.get("min"), "duration_s.min", minimum=0, optional=True)
        dmax = self.number(dur.get("max"), "duration_s.max", positive=True, optional=True)
        if dmin is not None and dmax is not None and dmin >= dmax:
            raise self.fail(f"min {dmin} must be below max {dmax}", "duration_s")

        ts = self.mapping(d.get("timestamps"), "timestamps", ("max_gap_periods", "max_sync_skew_ms"))
        cameras_raw = self.mapping(d.get("cameras"), "cameras", None)
        cameras = {cam: self.mapping(v, f"cameras.{cam}", None) for cam, v in cameras_raw.items()}

        groups = {}
        for group in ("observations", "actions"):
            g = self.mapping(d[group], group, None)
            if not g:
                raise self.fail("declare at least one key", group)
            groups[group] = {k: self.key_spec(k, v, group) for k, v in g.items()}
            for spec in groups[group].values():
                if spec.camera is not None and cameras and spec.camera not in cameras:
                    raise self.fail(
                        f"camera {spec.camera!r} is not declared under cameras", f"{group}.{spec.name}.camera"
                    )
        both = set(groups["observations"]) & set(groups["actions"])
        if both:
            key = sorted(both)[0]
            raise self.fail(f"key {key!r} is both an observation and an action", f"actions.{key}")

        md = self.mapping(d.get("metadata"), "metadata", ("required", "allowed", "language"))
        allowed_raw = self.mapping(md.get("allowed"), "metadata.allowed", None)
        allowed = {}
        for fname, values in allowed_raw.items():
            if not isinstance(values, list) or not values:
                raise self.fail("expected a non-empty list of allowed values", f"metadata.allowed.{fname}")
            allowed[fname] = tuple(values)

        q = self.mapping(
            d.get("quality"),
            "quality",
            (
                "position",
                "max_pause_s",
                "max_jerk",
                "max_frame_drop",
                "saturation_fraction",
                "min_operator_success",
                "max_duration_variance",
                "cameras",
            ),
        )
        cam_q = self.mapping(q.get("cameras"), "quality.cameras", tuple(CAMERA_DEFAULTS))
        camera_quality = {k: self.number(v, f"quality.cameras.{k}", minimum=0) for k, v in sorted(cam_q.items())}
        positions = []
        for i, ref in enumerate(self.strings(q.get("position"), "quality.position")):
            positions.append(self._position(ref, f"quality.position[{i}]", groups["observations"]))

        cov = self.mapping(d.get("coverage"), "coverage", ("axes", "min_per_cell"))
        split = self._split(d.get("split"))
        norm = self.mapping(d.get("normalize"), "normalize", ("default", "keys"))
        norm_keys_raw = self.mapping(norm.get("keys"), "normalize.keys", None)
        every_key = set(groups["observations"]) | set(groups["actions"])
        norm_keys = {}
        for k, v in norm_keys_raw.items():
            if k not in every_key:
                raise self.fail(f"{k!r} is not a declared observation or action key", f"normalize.keys.{k}")
            norm_keys[k] = self.string(v, f"normalize.keys.{k}", choices=NORMALIZE_POLICIES)
        export = self._export(d.get("export"), groups)
        rules_raw = self.mapping(d.get("rules"), "rules", None)
        rules = {}
        for code, sev in rules_raw.items():
            if not CODE_RE.match(code):
                raise self.fail(
                    "rule codes look like V101 (family letter F, S, V, T, M, Q, C or P and three digits)",
                    f"rules.{code}",
                )
            if sev is False:  # YAML 1.1 reads a bare `off` as false
                sev = "off"
            rules[code] = self.string(sev, f"rules.{code}", choices=SEVERITIES)

        ts_gap = self.number(ts.get("max_gap_periods", 2.0), "timestamps.max_gap_periods", positive=True)
        ts_skew = self.number(ts.get("max_sync_skew_ms", 15.0), "timestamps.max_sync_skew_ms", positive=True)
        return Contract(
            name=name,
            version=version,
            control_hz=control_hz,
            observations=groups["observations"],
            actions=groups["actions"],
            robot=robot,
            duration_min=dmin,
            duration_max=dmax,
            max_gap_periods=ts_gap,
            max_sync_skew_ms=ts_skew,
            cameras=cameras,
            metadata_required=self.strings(md.get("required"), "metadata.required"),
            metadata_allowed=allowed,
            metadata_language=self.string(md.get("language"), "metadata.language", optional=True),
            positions=tuple(positions),
            max_pause_s=self.number(q.get("max_pause_s", 3.0), "quality.max_pause_s", positive=True),
            max_jerk=self.number(q.get("max_jerk", 50.0), "quality.max_jerk", positive=True),
            max_frame_drop=self.number(q.get("max_frame_drop", 0.02), "quality.max_frame_drop", minimum=0, maximum=1),
            saturation_fraction=self.number(
                q.get("saturation_fraction", 0.05), "quality.saturation_fraction", minimum=0, maximum=1
            ),
            min_operator_success=self.number(
                q.get("min_operator_success", 0.8), "quality.min_operator_success", minimum=0, maximum=1
            ),
            max_duration_variance=self.number(
                q.get("max_duration_variance", 0.2), "quality.max_duration_variance", minimum=0
            ),
            camera_quality=camera_quality,
            coverage_axes=self.strings(cov.get("axes"), "coverage.axes"),
            min_per_cell=self.integer(cov.get("min_per_cell", 1), "coverage.min_per_cell"),
            split=split,
            normalize_default=self.string(
                norm.get("default", "mean_std"), "normalize.default", choices=NORMALIZE_POLICIES
            ),
            normalize_keys=norm_keys,
            export=export,
            rules=rules,
            card=self.mapping(d.get("card"), "card", None),
            annotation=self._annotation(d["annotation"], groups) if "annotation" in d else None,
            path=path,
            lines=dict(self.nodes.lines),
        )

    def _position(self, ref: str, dotted: str, observations: dict[str, KeySpec]) -> PositionRef:
        m = SLICE_RE.match(ref)
        if not m:
            raise self.fail(f"{ref!r} should look like ee_pose[0:3]", dotted)
        key = m.group("key")
        if key not in observations:
            raise self.fail(f"{key!r} is not a declared observation key", dotted)
        spec = observations[key]
        a = int(m.group("a")) if m.group("a") is not None else 0
        b = int(m.group("b")) if m.group("b") is not None else spec.shape[-1]
        if len(spec.shape) != 1 or not 0 <= a < b <= spec.shape[0] or b - a not in (2, 3):
            raise self.fail(f"{ref!r} must pick 2 or 3 position coordinates from a 1-D key", dotted)
        return PositionRef(key, a, b)

    def _split(self, value: Any) -> dict[str, Any]:
        s = self.mapping(value, "split", ("ratios", "stratify_by", "group_by", "holdout", "seed"))
        ratios_raw = self.mapping(
            s.get("ratios", {"train": 0.8, "val": 0.1, "test": 0.1}), "split.ratios", ("train", "val", "test")
        )
        ratios = {k: self.number(v, f"split.ratios.{k}", minimum=0, maximum=1) for k, v in ratios_raw.items()}
        if ratios and abs(sum(ratios.values()) - 1.0) > 1e-6:
            raise self.fail(f"ratios must add up to 1, they add up to {sum(ratios.values()):g}", "split.ratios")
        holdout_raw = self.mapping(s.get("holdout"), "split.holdout", None)
        holdout = {}
        for k, v in holdout_raw.items():
            if not isinstance(v, list):
                raise self.fail("expected a list of values that go to test", f"split.holdout.{k}")
            holdout[k] = list(v)
        return {
            "ratios": ratios,
            "stratify_by": list(self.strings(s.get("stratify_by"), "split.stratify_by")),
            "group_by": self.string(s.get("group_by"), "split.group_by", optional=True),
            "holdout": holdout,
            "seed": self.integer(s.get("seed", 0), "split.seed"),
        }

    def _annotation(self, value: Any, groups: dict[str, dict[str, KeySpec]]) -> AnnotationSpec:
        a = self.mapping(value, "annotation", ("min_agreement", "boundary_tolerance_frames", "subtasks", "success"))
        subtasks = self.strings(a.get("subtasks", list(SUBTASKS)), "annotation.subtasks")
        if not subtasks:
            raise self.fail("list at least one sub-task label", "annotation.subtasks")
        for i, label in enumerate(subtasks):
            if not KEY_RE.match(label):
                raise self.fail(
                    "sub-task labels may hold letters, digits, '_', '.', '-' only", f"annotation.subtasks[{i}]"
                )
        if len(set(subtasks)) != len(subtasks):
            raise self.fail("sub-task labels must be distinct", "annotation.subtasks")
        s = self.mapping(a.get("success"), "annotation.success", ("gripper", "open_at_end", "region", "load"))
        gripper = self.string(s.get("gripper"), "annotation.success.gripper", optional=True)
        if gripper is not None:
            spec = groups["actions"].get(gripper)
            if spec is None:
                raise self.fail(f"{gripper!r} is not a declared action key", "annotation.success.gripper")
            if spec.kind != "binary":
                raise self.fail(f"{gripper!r} must be a binary action (kind: binary)", "annotation.success.gripper")
        open_at_end = s.get("open_at_end", True)
        if not isinstance(open_at_end, bool):
            raise self.fail(f"expected true/false, got {_kind(open_at_end)}", "annotation.success.open_at_end")
        region = None
        if s.get("region") is not None:
            where = "annotation.success.region"
            r = self.mapping(s["region"], where, ("position", "min", "max"), required=("position", "min", "max"))
            ref = self._position(
                self.string(r["position"], f"{where}.position"), f"{where}.position", groups["observations"]
            )
            bounds = []
            for side in ("min", "max"):
                v = r[side]
                if not isinstance(v, list) or len(v) != ref.stop - ref.start:
                    raise self.fail(
                        f"expected {ref.stop - ref.start} numbers, one per coordinate of {ref}", f"{where}.{side}"
                    )
                bounds.append(tuple(self.number(x, f"{where}.{side}[{i}]") for i, x in enumerate(v)))
            if any(lo >= hi for lo, hi in zip(*bounds)):
                raise self.fail("each min must be below its max", where)
            region = (ref, bounds[0], bounds[1])
        load = None
        if s.get("load") is not None:
            where = "annotation.success.load"
            ld = self.mapping(s["load"], where, ("stream", "axis", "min"), required=("stream", "min"))
            load = (
                self.string(ld["stream"], f"{where}.stream", pattern=KEY_RE),
                self.integer(ld.get("axis", 0), f"{where}.axis"),
                self.number(ld["min"], f"{where}.min", positive=True),
            )
        return AnnotationSpec(
            min_agreement=self.number(a.get("min_agreement", 0.95), "annotation.min_agreement", minimum=0, maximum=1),
            boundary_tolerance_frames=self.integer(
                a.get("boundary_tolerance_frames", 5), "annotation.boundary_tolerance_frames"
            ),
            subtasks=subtasks,
            success=SuccessCriterion(gripper=gripper, open_at_end=open_at_end, region=region, load=load),
        )

    def _export(self, value: Any, groups: dict[str, dict[str, KeySpec]]) -> dict[str, Any]:
        e = self.mapping(value, "export", ("state", "action", "images"))
        state = self.strings(e.get("state"), "export.state")
        action = self.strings(e.get("action"), "export.action")
        for i, k in enumerate(state):
            if k not in groups["observations"]:
                raise self.fail(f"{k!r} is not a declared observation key", f"export.state[{i}]")
        for i, k in enumerate(action):
            if k not in groups["actions"]:
                raise self.fail(f"{k!r} is not a declared action key", f"export.action[{i}]")
        images = self.mapping(e.get("images"), "export.images", None)
        for k, cam in images.items():
            if k not in groups["observations"]:
                raise self.fail(f"{k!r} is not a declared observation key", f"export.images.{k}")
            self.string(cam, f"export.images.{k}")
        return {"state": list(state), "action": list(action), "images": dict(images)}


def _kind(value: Any) -> str:
    if value is None:
        return "nothing (null)"
    return {
        dict: "a mapping",
        list: "a list",
        str: "a string",
        bool: "true/false",
        int: "a number",
        float: "a number",
    }.get(type(value), type(value).__name__)


def parse_contract(text: str, path: str | None = None) -> Contract:
    """Parse contract text; every failure is a ContractError naming file, line and field."""
    nodes = _Nodes(path)
    try:
        return _parse(nodes, text, path)
    except RecursionError:  # YAML's composer recurses once per level: [[[[...]]]] 50,000 deep
        raise ContractError("nested too deeply; a contract is a few levels of mappings and lists", path=path) from None


def _parse(nodes: _Nodes, text: str, path: str | None) -> Contract:
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark is not None else None
        problem = exc.problem or exc.context or "invalid YAML"
        if (
            exc.context
            and exc.context_mark is not None
            and exc.problem_mark is not None
            and exc.context_mark.line != exc.problem_mark.line
        ):
            problem += f" ({exc.context} started on line {exc.context_mark.line + 1})"
        raise ContractError(f"YAML syntax error: {problem}", path=path, line=line) from None
    except yaml.YAMLError as exc:
        raise ContractError(f"YAML syntax error: {exc}", path=path) from None
    if root is None:
        raise ContractError("the contract is empty", path=path, line=1)
    raw = nodes.value(root, "")
    return _Schema(nodes, root).contract(raw, path)


def load_contract(path: str | Path) -> Contract:
    """The contract in the file at path. Only a regular file is read (a FIFO or /dev/zero is
    refused at once, not read), and at most MAX_CONTRACT_BYTES + 1 of its bytes."""
    from democli.safepath import FileTooLarge, NotRegularFile, read_regular

    shown = str(path)
    try:
        data = read_regular(path, MAX_CONTRACT_BYTES, follow_symlinks=True, what="contract")
    except FileTooLarge:
        raise ContractError(
            f"over {MAX_CONTRACT_BYTES} bytes; a contract is at most {MAX_CONTRACT_BYTES}", path=shown
        ) from None
    except NotRegularFile as exc:
        if os.path.isdir(path):
            raise ContractError("is a folder, not a contract file", path=shown) from None
        raise ContractError(exc.message.split(": ", 1)[-1], path=shown, hint=exc.hint) from None
    except FileNotFoundError:
        raise ContractError("no such file", path=shown) from None
    except IsADirectoryError:
        raise ContractError("is a folder, not a contract file", path=shown) from None
    except OSError as exc:
        raise ContractError(f"cannot read: {exc.strerror}", path=shown) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise ContractError("not UTF-8 text", path=shown, line=line) from None
    return parse_contract(text, shown)
