"""A draft contract from a sample of episodes: ``democli contract infer IN > my.yaml``.

What the draft holds, and where each part comes from:

- keys, shapes and dtypes as the reader presents them (per-step rewards, dones and success,
  ``steps/*``, are no contract key; with ``source:`` naming the native
  array for foreign layouts), each filed by its role: a feature named like an action
  (``action``, ``actions``, ``action_*``) is an action wherever the layout put it; the rest
  (``observation.*``, ``state``, ``qpos``, ``image``, ``eef_*``, ``joint_*``...) are observations;
- a range per dimension: the observed bounds widened by a quarter of that dimension's span and
  rounded outward by one step of its magnitude (so no observed value sits on a bound, which
  would read as saturation) — except a continuous dimension pinned at one extreme in more than
  ``saturation_fraction`` of the frames while the rest of the key moves: that extreme is kept
  as the bound, exactly, so validate reports the clipping (V103) instead of the draft hiding it;
- quaternions: a 4-slice of a vector whose norm is 1 in every sampled frame;
- the control rate and robot the dataset declares (LeRobot ``meta/info.json`` ``fps`` and
  ``robot_type``, robomimic ``env_args``, a replay buffer's ``config.yaml``), else the median
  timestamp step; when the timestamps
  disagree with the declared rate the draft says so in a comment (validate's timing rules
  report it);
- duration bounds widened to half the shortest and twice the longest sampled episode, and the
  metadata fields every sampled episode has.

Everything a person must confirm is marked ``# CONFIRM``; the draft is valid as written. An
input with no episode that opens is an InputError (exit 2) naming what is missing.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from democli.errors import InputError, UsageError
from democli.formats import open_input
from democli.formats.canonical import parse_metadata

SAMPLE = 100  # episodes read: numeric arrays are cheap, and a range from 20 of 100 misses real episodes
NAME_RE = re.compile(r"[^A-Za-z0-9_.\-]")
ACTION_NAME = re.compile(r"^actions?([._\-].*)?$", re.IGNORECASE)
MARGIN = 0.25  # of a dimension's observed span: unsampled episodes reach a little further
PINNED = 0.05  # share of frames at one extreme that makes a dimension pinned (= saturation_fraction)
DISCRETE_VALUES = 10  # a dimension with at most this many distinct values is a switch, not clipped
QUATERNION_TOL = 0.01  # |norm - 1| of every sampled frame (V104's threshold)
RATE_TOL = 0.05  # relative disagreement between declared and measured rates worth a comment
_NUMERIC = ("uint8", "uint16", "int8", "int16", "int32", "int64", "float16", "float32", "float64", "bool")


@dataclass
class KeyStats:
    shape: tuple[int, ...]
    dtype: str
    image: bool
    source: str | None
    group: str = "observations"
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    at_lo: np.ndarray | None = None  # frames at the running minimum while another dimension moved
    at_hi: np.ndarray | None = None
    frames: int = 0
    distinct: list[set] = field(default_factory=list)  # up to DISCRETE_VALUES + 1 values per dimension
    binary: bool = True
    names: list[str] | None = None
    quat_dev: np.ndarray | None = None  # worst |norm - 1| per 4-slice start
    quat_moves: np.ndarray | None = None

    def add(self, arr: np.ndarray) -> None:
        """Fold one episode's (T, D) float64 values in."""
        finite = np.isfinite(arr)
        if not finite.any():
            return
        lo = np.fmin.reduce(np.where(finite, arr, np.inf), axis=0)
        hi = np.fmax.reduce(np.where(finite, arr, -np.inf), axis=0)
        if arr.shape[1] == 1:  # nothing else to move: every frame counts
            moved = np.ones(arr.shape, dtype=bool)
        else:
            moved = np.zeros(arr.shape, dtype=bool)
            if len(arr) > 1:
                step = np.abs(np.diff(arr, axis=0)) > 0
                moved[1:] = (step.sum(axis=1, keepdims=True) - step) > 0  # another dimension changed
        n_lo = ((arr == lo) & moved).sum(axis=0)
        n_hi = ((arr == hi) & moved).sum(axis=0)
        if self.lo is None:
            self.lo, self.hi, self.at_lo, self.at_hi = lo, hi, n_lo, n_hi
            self.distinct = [set() for _ in range(arr.shape[1])]
        else:
            self.at_lo = np.where(lo < self.lo, n_lo, np.where(lo == self.lo, self.at_lo + n_lo, self.at_lo))
            self.at_hi = np.where(hi > self.hi, n_hi, np.where(hi == self.hi, self.at_hi + n_hi, self.at_hi))
            self.lo, self.hi = np.fmin(self.lo, lo), np.fmax(self.hi, hi)
        self.frames += len(arr)
        for d, seen in enumerate(self.distinct):
            if len(seen) <= DISCRETE_VALUES:
                seen.update(np.unique(arr[:, d][finite[:, d]])[: DISCRETE_VALUES + 1].tolist())
        self.binary = self.binary and bool(np.isin(arr[finite], (0.0, 1.0)).all())
        if len(self.shape) == 1 and self.shape[0] >= 4 and self.dtype.startswith("float"):
            width = self.shape[0]
            dev = np.array([_norm_dev(arr[:, a : a + 4]) for a in range(width - 3)])
            moves = np.array([bool((np.ptp(arr[:, a : a + 4], axis=0) > 1e-6).any()) for a in range(width - 3)])
            self.quat_dev = dev if self.quat_dev is None else np.fmax(self.quat_dev, dev)
            self.quat_moves = moves if self.quat_moves is None else self.quat_moves | moves

    def pinned(self, d: int) -> tuple[bool, bool]:
        """(low, high): is dimension d held at that extreme (a clipped signal)?"""
        if self.binary or len(self.distinct[d]) <= DISCRETE_VALUES or not self.frames:
            return False, False
        low, high = self.at_lo[d] / self.frames > PINNED, self.at_hi[d] / self.frames > PINNED
        if low and high:  # open and closed, both ends held: a gripper-like switch, not clipping
            return False, False
        return bool(low), bool(high)

    def quaternion(self) -> int | None:
        """The start of the 4-slice that is a unit quaternion in every sampled frame, if any."""
        if self.quat_dev is None:
            return None
        ok = np.flatnonzero((self.quat_dev <= QUATERNION_TOL) & self.quat_moves)
        if not ok.size:
            return None
        return int(ok[np.argmin(self.quat_dev[ok])])


def _norm_dev(q: np.ndarray) -> float:
    with np.errstate(invalid="ignore"):
        dev = np.abs(np.linalg.norm(q, axis=1) - 1.0)
    dev = dev[np.isfinite(dev)]
    return float(dev.max()) if dev.size else math.inf


@dataclass
class Inferred:
    text: str
    episodes_sampled: int
    input_format: str
    keys: dict[str, KeyStats] = field(default_factory=dict)


@dataclass
class Declared:
    """What the dataset says about itself, and where it says it."""

    fps: float | None = None
    robot: str | None = None
    where: str | None = None
    env: str | None = None


def _sample(refs, n: int):
    if len(refs) <= n:
        return list(refs)
    idx = np.linspace(0, len(refs) - 1, n).round().astype(int)
    return [refs[i] for i in sorted(set(idx.tolist()))]


def round_out(lo: float, hi: float) -> tuple[float, float]:
    """Bounds one step of the values' magnitude outside [lo, hi], never equal to either."""
    mag = max(abs(lo), abs(hi), 1e-3)
    step = 10.0 ** (math.floor(math.log10(mag)) - 1)
    a = math.floor(lo / step) * step
    b = math.ceil(hi / step) * step
    if a >= lo:
        a -= step
    if b <= hi:
        b += step
    return float(f"{a:.6g}"), float(f"{b:.6g}")


def _rate(periods: list[float]) -> float | None:
    if not periods:
        return None
    hz = 1.0 / float(np.median(periods))
    return float(round(hz)) if abs(hz - round(hz)) < 0.05 * hz else float(f"{hz:.4g}")


def role(native: str | None, presented: str) -> str:
    """``observations`` or ``actions``: LeRobot's ``action*`` / ``observation.*`` conventions and
    the names people use, whatever group the layout filed the array under."""
    group, _, key = presented.partition("/")
    name = (native or key).rsplit("/", 1)[-1]
    if (native or "").startswith("observation.") or name.startswith("observation"):
        return "observations"
    if ACTION_NAME.match(name) or ACTION_NAME.match(key):
        return "actions"
    return group


def _declared(inp) -> Declared:
    facts = inp.facts or {}
    if facts.get("format") == "lerobot":
        from democli.formats.lerobot import Meta

        info = Meta(inp.root).info
        robot = info.get("robot_type")
        fps = info.get("fps")
        return Declared(
            float(fps) if isinstance(fps, (int, float)) and not isinstance(fps, bool) and fps > 0 else None,
            robot if isinstance(robot, str) and robot and robot != "unknown" else None,
            "meta/info.json",
        )
    if facts.get("format") == "rlds" and facts.get("fps"):  # democli's own RLDS export: metadata.json
        return Declared(float(facts["fps"]), None, "metadata.json")
    if facts.get("format") == "diffusion-policy" and facts.get("fps"):  # democli's own DP export
        return Declared(float(facts["fps"]), None, "config.yaml")
    if facts.get("format") == "rlds":
        info_path = Path(inp.root) / "dataset_info.json"
        try:
            info = json.loads(info_path.read_text())
        except (OSError, ValueError):
            return Declared()
        for where in (info, info.get("metadata") if isinstance(info.get("metadata"), dict) else {}):
            for k in ("control_hz", "fps", "control_frequency", "frequency"):
                v = where.get(k)
                try:
                    v = float(v)
                except (TypeError, ValueError):
                    continue
                if v > 0:
                    return Declared(v, None, "dataset_info.json")
    return Declared()


def _from_env_args(md: dict, declared: Declared) -> Declared:
    """robomimic: the simulator's control frequency, robots and env name from ``env_args``."""
    env = md.get("env_args")
    if not isinstance(env, dict) or declared.where:
        return declared
    kwargs = env.get("env_kwargs") if isinstance(env.get("env_kwargs"), dict) else {}
    fps = kwargs.get("control_freq")
    robots = kwargs.get("robots")
    if isinstance(robots, list):
        robots = "+".join(str(r) for r in robots) if robots else None
    fps = float(fps) if isinstance(fps, (int, float)) and not isinstance(fps, bool) and fps > 0 else None
    name = env.get("env_name") if isinstance(env.get("env_name"), str) else None
    return Declared(
        fps, robots if isinstance(robots, str) and robots else None, "env_args" if fps or robots or name else None, name
    )


def infer_contract(path: Path, input_format: str = "auto", sample: int = SAMPLE, name: str | None = None) -> Inferred:
    from democli.contract import KEY_RE, NAME_HELP

    if name is not None and not KEY_RE.match(name):
        raise UsageError(f"--name {name!r} is not a valid contract name: {NAME_HELP}")
    inp = open_input(Path(path), input_format)
    if not inp.refs:
        raise InputError(
            f"{path}: no episodes to infer a contract from: {_nothing_here(inp)}",
            hint="point democli at a dataset that holds its episode data",
        )
    declared = _declared(inp)
    refs = _sample(inp.refs, sample)
    keys: dict[str, KeyStats] = {}
    periods: list[float] = []
    durations: list[float] = []
    metadata_seen: list[set[str]] = []
    language = None
    derived = bool((inp.facts or {}).get("derived_clock"))
    features = {}
    if (inp.facts or {}).get("format") == "lerobot":
        from democli.formats.lerobot import Meta

        features = Meta(inp.root).features
    opened, failures = 0, []
    absent: dict[str, tuple[str, int]] = {}  # presented path -> (message, episodes where it is absent)
    for ref in refs:
        try:
            episode = inp.open(ref)
        except Exception as exc:  # validate reports it; a draft contract is made from what opens
            failures.append(f"{ref.id}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
            continue
        opened += 1
        with episode:
            native_of = {v: k for k, v in (getattr(episode, "native", {}) or {}).items()}
            derived = derived or bool(getattr(episode, "derived_clock", False))
            for p, blocked in episode.blocked.items():
                if blocked.reason == "missing" and p.count("/") == 1:
                    msg, n = absent.get(p, (blocked.message, 0))
                    absent[p] = (msg, n + 1)
            if "timestamps" in episode.arrays:
                ts = np.asarray(episode.read("timestamps"), dtype=np.float64)
                d = np.diff(ts)
                d = d[np.isfinite(d) & (d > 0)]
                periods.extend(d.tolist())
                if len(ts) > 1 and np.isfinite(ts[[0, -1]]).all():
                    durations.append(float(ts[-1] - ts[0]))
            for p, info in sorted(episode.arrays.items()):
                group = p.split("/", 1)[0]
                if group not in ("observations", "actions") or p.count("/") != 1:
                    continue
                image = len(info.frame_shape) >= 2 and info.dtype in ("uint8", "uint16")
                src = native_of.get(p)
                if src is not None and info.compression == "video":
                    src = "video:" + src
                ks = keys.get(p)
                if ks is None:
                    want = "observations" if image else role(src, p)
                    source = src if src is not None and src != p else None
                    if want != group and source is None:
                        source = p  # the canonical path itself, moved into the other group
                    ks = keys[p] = KeyStats(tuple(info.frame_shape), info.dtype, image, source, want)
                    if features and src in features:
                        from democli.formats.lerobot import flat_names

                        names = flat_names(features[src].get("names"))
                        if names and len(info.frame_shape) == 1 and len(names) == info.frame_shape[0]:
                            ks.names = names
                if image or info.dtype not in _NUMERIC or info.frame_shape != ks.shape:
                    continue
                arr = np.asarray(episode.read(p))
                if not arr.size:
                    continue
                ks.add(arr.reshape(len(arr), -1).astype(np.float64))
            try:
                md = parse_metadata(episode.metadata_raw) if episode.metadata_raw else {}
            except ValueError:
                md = {}
            declared = _from_env_args(md, declared)
            metadata_seen.append({k for k, v in md.items() if v is not None})
            for candidate in ("task", "language_instruction", "language", "task_variant"):
                if language is None and md.get(candidate):
                    language = candidate
    if not opened:
        shown = "; ".join(failures[:3]) + (f"; and {len(failures) - 3} more" if len(failures) > 3 else "")
        raise InputError(
            f"{path}: none of the {len(refs)} sampled episodes could be read ({shown})",
            hint="democli validate names what is wrong with each episode",
        )
    for p, k in keys.items():  # a moved key whose name the other group already has stays where it was
        group = p.split("/", 1)[0]
        if k.group != group and any(q.split("/", 1)[0] == k.group and _key_name(q) == _key_name(p) for q in keys):
            k.group = group
            if k.source == p:
                k.source = None
    present = set(keys)
    omitted = {p: msg for p, (msg, n) in sorted(absent.items()) if p not in present}
    groups = {g: [p for p, k in keys.items() if k.group == g] for g in ("observations", "actions")}
    if not groups["actions"] or not groups["observations"]:
        missing = "action" if not groups["actions"] else "observation"
        found = ", ".join(sorted((keys[p].source or p) for p in keys)) or "no arrays"
        why = f" ({len(omitted)} declared but absent: {', '.join(sorted(omitted))})" if omitted else ""
        raise InputError(
            f"{path}: no {missing} key to put in a contract; found {found}{why}",
            hint=f"write the contract by hand and name where the {missing} lives with source: "
            "(docs/readers.md), or choose the layout with --input-format",
        )
    measured = None if derived else _rate(periods)
    text = _render(
        name or _name(path),
        inp.format,
        keys,
        measured,
        declared,
        derived,
        durations,
        metadata_seen,
        language,
        len(refs),
        len(inp.refs),
        omitted,
    )
    return Inferred(text, len(refs), inp.format, keys)


def _nothing_here(inp) -> str:
    facts = inp.facts or {}
    missing = facts.get("data_missing") or {}
    if missing:
        files = sorted(missing)
        n = sum(len(v) for v in missing.values())
        shown = ", ".join(files[:3]) + (f" and {len(files) - 3} more" if len(files) > 3 else "")
        return f"the metadata lists {n} episodes but their data files are missing ({shown})"
    if facts.get("format") == "lerobot":
        videos = (
            sorted(p.relative_to(inp.root).as_posix() for p in (Path(inp.root) / "videos").rglob("*.mp4"))
            if (Path(inp.root) / "videos").is_dir()
            else []
        )
        where = f"; only videos are here ({len(videos)} under videos/)" if videos else ""
        return f"meta/ lists no episodes and data/ holds no parquet file with an episode_index{where}"
    return f"the {inp.format} input holds zero episodes"


def _name(path: Path) -> str:
    """A valid contract name from any folder or file name (a name starts with a letter or '_')."""
    p = Path(path)
    stem = p.name if p.is_dir() else p.stem
    if re.fullmatch(r"\d+\.\d+\.\d+", stem) and p.parent.name:
        stem = p.parent.name
    stem = NAME_RE.sub("-", stem).strip("-.") or "dataset"
    return stem if re.match(r"[A-Za-z_]", stem) else f"dataset-{stem}"


def _flow(d: dict) -> str:
    parts = []
    for k, v in d.items():
        parts.append(f"{k}: {_scalar(v)}")
    return "{" + ", ".join(parts) + "}"


def _scalar(v) -> str:
    if isinstance(v, dict):
        return _flow(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    return json.dumps(str(v))


def _key_name(path: str) -> str:
    return NAME_RE.sub("_", path.split("/", 1)[1])


def _ranges(k: KeyStats, margin: float) -> tuple[list, list[str]]:
    """(the ``range`` value, notes on pinned dimensions): per dimension for vectors, one pair otherwise."""
    pairs, notes = [], []
    for d in range(len(k.lo)):
        lo, hi = float(k.lo[d]), float(k.hi[d])
        pad = margin * (hi - lo)
        a, b = round_out(lo - pad, hi + pad)
        pin_lo, pin_hi = k.pinned(d)
        if pin_lo:
            a = lo
        if pin_hi:
            b = hi
        if pin_lo or pin_hi:
            share = (k.at_lo[d] if pin_lo else k.at_hi[d]) / k.frames
            label = k.names[d] if k.names and d < len(k.names) else f"dimension {d}"
            notes.append(
                f"{label} sits at {lo if pin_lo else hi:.6g} in {share:.0%} of sampled frames while "
                "the rest moves: kept as its bound, so validate reports the clipping (V103)"
            )
        pairs.append([a, b])
    if len(k.shape) != 1 or len(pairs) == 1 or all(p == pairs[0] for p in pairs):
        return [min(p[0] for p in pairs), max(p[1] for p in pairs)], notes
    return pairs, notes


CAMERA_NAMESPACES = ("observation.images.", "observations/images/")  # LeRobot's and ALOHA's camera names


def _cameras(keys: dict[str, KeyStats]) -> dict[str, str]:
    """Each image key's camera: the source's own camera name (LeRobot ``observation.images.top``,
    ALOHA ``observations/images/top`` -> ``top``), which every export puts back in its namespace
    (LeRobot ``observation.images.<camera>``), else the key's name; the key's name where two
    keys would share one."""
    names = {}
    for p, k in sorted(keys.items()):
        if not k.image:
            continue
        src = (k.source or "").removeprefix("video:")
        ns = next((n for n in CAMERA_NAMESPACES if src.startswith(n) and len(src) > len(n)), None)
        names[p] = NAME_RE.sub("_", src[len(ns) :]) if ns else _key_name(p)
    taken = list(names.values())
    return {p: (name if taken.count(name) == 1 else _key_name(p)) for p, name in names.items()}


def _camera_lines(keys: dict[str, KeyStats], omitted: dict[str, str]) -> list[str]:
    """The ``cameras:`` block: one entry per image key the draft declares, and a comment for each
    declared camera left out because its videos are absent."""
    lines = []
    cameras = sorted(_cameras(keys).values())
    if cameras:
        lines.append("cameras:")
        for cam in cameras:
            lines.append(f"  {cam}: {{model: null, intrinsics: null, extrinsics: null}}   # CONFIRM: camera model")
    for p, msg in omitted.items():
        lines.append(
            f"# {_key_name(p)}: left out of this draft: every sampled episode lacks it ({msg}); "
            "validate reports the missing files (F203)"
        )
    return lines


def _render(
    name, fmt, keys, measured, declared, derived, durations, metadata_seen, language, sampled, total, omitted
) -> str:
    lines = [
        f"# Draft contract inferred by democli from {sampled} of {total} episodes ({fmt}).",
        "# Lines marked CONFIRM are guesses a person must check before production collection.",
        f"contract: {json.dumps(name)}",
        "version: 0.1.0",
    ]
    if declared.robot:
        lines.append(
            f"robot: {{platform: {json.dumps(declared.robot)}}}   # from {declared.where}; CONFIRM: the end effector"
        )
    else:
        lines.append("robot: {platform: unknown}            # CONFIRM: the robot and end effector")
    if declared.env:
        lines.append(f"# environment: {declared.env} (from {declared.where})")
    if declared.fps:
        lines.append(f"control_hz: {declared.fps:g}                      # declared in {declared.where}")
        if measured is not None and abs(measured - declared.fps) > RATE_TOL * declared.fps:
            lines.append(
                f"# CONFIRM: the timestamps' median step gives {measured:g} Hz, not the declared "
                f"{declared.fps:g}; validate's timing rules report the difference"
            )
    elif measured is None:
        lines.append(
            "control_hz: 10                      # CONFIRM: the layout stores no clock; set the recording's rate"
        )
    else:
        lines.append(f"control_hz: {measured:g}                      # from the median timestamp step")
    if durations:
        lo, hi = math.floor(min(durations) * 5) / 10, math.ceil(max(durations) * 2 + 1)
        lines.append(
            f"duration_s: {{min: {lo:g}, max: {hi:g}}}      # CONFIRM: half the shortest, twice "
            "the longest sampled episode"
        )
    lines.extend(_camera_lines(keys, omitted))
    margin = MARGIN if sampled < total else MARGIN / 2.5
    camera_of = _cameras(keys)
    for group in ("observations", "actions"):
        lines.append(f"{group}:")
        for p, k in sorted(keys.items(), key=lambda kv: _key_name(kv[0])):
            if k.group != group:
                continue
            spec: dict = {"shape": list(k.shape), "dtype": k.dtype}
            notes: list[str] = []
            comment = "" if k.image else "   # CONFIRM: units and the range's limits"
            if k.image:
                spec["camera"] = camera_of[p]
            elif k.lo is not None and np.isfinite(k.lo).all() and np.isfinite(k.hi).all():
                if k.binary:
                    spec["range"] = [0.0, 1.0]
                    spec["kind"] = "binary"
                else:
                    spec["range"], notes = _ranges(k, margin)
                    start = k.quaternion()
                    if start is not None:
                        order = "xyzw"
                        if k.names and k.names[start].lower().rstrip("_").endswith("w"):
                            order = "wxyz"
                        spec["quaternion"] = {"slice": [start, start + 4], "order": order}
                        comment += "; the quaternion's order"
            if k.source:
                spec["source"] = k.source
            if k.names:
                spec["names"] = k.names
            for note in notes:
                lines.append(f"  # {_key_name(p)}: {note}")
            lines.append(f"  {_key_name(p)}: {_flow(spec)}{comment}")
    required = sorted(set.intersection(*metadata_seen)) if metadata_seen else []
    lines.append("metadata:")
    lines.append(f"  required: {_scalar(required)}        # fields every sampled episode has")
    if language:
        lines.append(f"  language: {language}")
    lines.append("rules: {}")
    return "\n".join(lines) + "\n"
