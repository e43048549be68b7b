"""The contract's schema: one parsed mapping checked field by field (types, choices, ranges, keys
that must be declared) and built into the model, with the defaults of ``defaults``."""

from __future__ import annotations

import math
import re
from typing import Any, Literal, overload

from democli.contract.defaults import CAMERA_DEFAULTS, DEFAULTS
from democli.contract.model import (
    ACTION_TYPES,
    DTYPES,
    KINDS,
    NORMALIZE_POLICIES,
    SEVERITIES,
    AnnotationSpec,
    Contract,
    KeySpec,
    PositionRef,
    Quaternion,
    SuccessCriterion,
)
from democli.errors import ContractError

CODE_RE = re.compile(r"^[FSVTMQCP][0-9]{3}$")
KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")
SLICE_RE = re.compile(r"^(?P<key>[A-Za-z_][A-Za-z0-9_.\-]*)(\[(?P<a>\d+):(?P<b>\d+)\])?$")
NAME_HELP = (
    "a contract name starts with a letter or '_' and holds letters, digits, '_', '.', '-' only "
    "(e.g. dataset-2024-05-01)"
)
VERSION_RE = re.compile(r"^\d+\.\d+\.\d+([.\-+][0-9A-Za-z.\-]+)?$")


class Schema:
    """Checks one parsed mapping against the contract's schema, field by field."""

    def __init__(self, path: str | None, lines: dict[str, int]):
        self.path = path
        self.lines = lines  # each value's line, by its dotted field (the YAML nodes')

    def fail(self, message: str, dotted: str) -> ContractError:
        line = self.lines.get(dotted)
        if line is None and "." in dotted:
            line = self.lines.get(dotted.rsplit(".", 1)[0])
        return ContractError(message, path=self.path, line=line, field=dotted)

    def mapping(
        self, value: Any, dotted: str, allowed: tuple[str, ...] | None, required: tuple[str, ...] = ()
    ) -> dict[str, Any]:
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise self.fail(f"expected a mapping, got {kind_of(value)}", dotted)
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
                    path=self.path,
                    line=self.lines.get(dotted, 1) if dotted else None,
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
            raise self.fail(f"expected a number, got {kind_of(value)}", dotted)
        if positive and value <= 0:
            raise self.fail(f"must be greater than 0, got {value}", dotted)
        if minimum is not None and value < minimum:
            raise self.fail(f"must be at least {minimum}, got {value}", dotted)
        if maximum is not None and value > maximum:
            raise self.fail(f"must be at most {maximum}, got {value}", dotted)
        return float(value)

    def setting(
        self,
        block: dict[str, Any],
        dotted: str,
        *,
        positive: bool = False,
        minimum: float | None = None,
        maximum: float | None = None,
    ) -> float:
        """The number a contract sets at ``dotted`` (``block`` holds its last part), else its default."""
        value = block.get(dotted.rsplit(".", 1)[1], DEFAULTS[dotted])
        return self.number(value, dotted, positive=positive, minimum=minimum, maximum=maximum)

    def integer(self, value: Any, dotted: str, minimum: int = 0) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(f"expected a whole number, got {kind_of(value)}", dotted)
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
            raise self.fail(f"expected a string, got {kind_of(value)}", dotted)
        if choices is not None and value not in choices:
            raise self.fail(f"must be one of {', '.join(choices)}; got {value!r}", dotted)
        if pattern is not None and not pattern.match(value):
            raise self.fail(f"{value!r} is not a valid value here", dotted)
        return value

    def strings(self, value: Any, dotted: str) -> tuple[str, ...]:
        if value is None:
            return ()
        if not isinstance(value, list):
            raise self.fail(f"expected a list, got {kind_of(value)}", dotted)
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
            order = self.string(
                q.get("order", DEFAULTS["key.quaternion.order"]), f"{dotted}.quaternion.order", choices=("xyzw", "wxyz")
            )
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
            kind=self.string(v.get("kind", DEFAULTS["key.kind"]), f"{dotted}.kind", choices=KINDS),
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
            raise ContractError(f"a contract is a mapping of fields, got {kind_of(raw)}", path=path, line=1)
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

        ts_gap = self.setting(ts, "timestamps.max_gap_periods", positive=True)
        ts_skew = self.setting(ts, "timestamps.max_sync_skew_ms", positive=True)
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
            max_pause_s=self.setting(q, "quality.max_pause_s", positive=True),
            max_jerk=self.setting(q, "quality.max_jerk", positive=True),
            max_frame_drop=self.setting(q, "quality.max_frame_drop", minimum=0, maximum=1),
            saturation_fraction=self.setting(q, "quality.saturation_fraction", minimum=0, maximum=1),
            min_operator_success=self.setting(q, "quality.min_operator_success", minimum=0, maximum=1),
            max_duration_variance=self.setting(q, "quality.max_duration_variance", minimum=0),
            camera_quality=camera_quality,
            coverage_axes=self.strings(cov.get("axes"), "coverage.axes"),
            min_per_cell=self.integer(
                cov.get("min_per_cell", DEFAULTS["coverage.min_per_cell"]), "coverage.min_per_cell"
            ),
            split=split,
            normalize_default=self.string(
                norm.get("default", DEFAULTS["normalize.default"]), "normalize.default", choices=NORMALIZE_POLICIES
            ),
            normalize_keys=norm_keys,
            export=export,
            rules=rules,
            card=self.mapping(d.get("card"), "card", None),
            annotation=self._annotation(d["annotation"], groups) if "annotation" in d else None,
            path=path,
            lines=dict(self.lines),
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
            s.get("ratios", dict(DEFAULTS["split.ratios"])), "split.ratios", ("train", "val", "test")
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
            "seed": self.integer(s.get("seed", DEFAULTS["split.seed"]), "split.seed"),
        }

    def _annotation(self, value: Any, groups: dict[str, dict[str, KeySpec]]) -> AnnotationSpec:
        a = self.mapping(value, "annotation", ("min_agreement", "boundary_tolerance_frames", "subtasks", "success"))
        subtasks = self.strings(a.get("subtasks", list(DEFAULTS["annotation.subtasks"])), "annotation.subtasks")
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
        open_at_end = s.get("open_at_end", DEFAULTS["annotation.success.open_at_end"])
        if not isinstance(open_at_end, bool):
            raise self.fail(f"expected true/false, got {kind_of(open_at_end)}", "annotation.success.open_at_end")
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
                self.integer(ld.get("axis", DEFAULTS["annotation.success.load.axis"]), f"{where}.axis"),
                self.number(ld["min"], f"{where}.min", positive=True),
            )
        return AnnotationSpec(
            min_agreement=self.setting(a, "annotation.min_agreement", minimum=0, maximum=1),
            boundary_tolerance_frames=self.integer(
                a.get("boundary_tolerance_frames", DEFAULTS["annotation.boundary_tolerance_frames"]),
                "annotation.boundary_tolerance_frames",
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


def kind_of(value: Any) -> str:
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
