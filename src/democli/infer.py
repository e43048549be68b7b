"""A draft contract from a sample of episodes: ``democli contract infer IN > my.yaml``.

Keys, shapes and dtypes as the reader presents them (with ``source:`` naming the native
array for foreign layouts), observed ranges widened by a quarter of their span and rounded
outward by one step of their magnitude (so no observed value sits on a bound, which would read as saturation), the
control rate from the median timestamp step (or the layout's declared fps), duration bounds
widened to half the shortest and twice the longest sampled episode, and the metadata fields
every sampled episode has. Everything a person must confirm is marked ``# CONFIRM``.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from democli.formats import open_input
from democli.formats.canonical import parse_metadata

SAMPLE = 20
NAME_RE = re.compile(r"[^A-Za-z0-9_.\-]")


@dataclass
class KeyStats:
    shape: tuple[int, ...]
    dtype: str
    image: bool
    source: str | None
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    binary: bool = True
    names: list[str] | None = None


@dataclass
class Inferred:
    text: str
    episodes_sampled: int
    input_format: str
    keys: dict[str, KeyStats] = field(default_factory=dict)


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


def infer_contract(path: Path, input_format: str = "auto", sample: int = SAMPLE,
                   name: str | None = None) -> Inferred:
    inp = open_input(Path(path), input_format)
    refs = _sample(inp.refs, sample)
    keys: dict[str, KeyStats] = {}
    periods: list[float] = []
    durations: list[float] = []
    metadata_seen: list[set[str]] = []
    language = None
    derived = bool((inp.facts or {}).get("derived_clock"))
    fps = None
    features = {}
    if (inp.facts or {}).get("format") == "lerobot":
        from democli.formats.lerobot import Meta, flat_names

        meta = Meta(inp.root)
        fps, features = meta.fps, meta.features
    for ref in refs:
        try:
            episode = inp.open(ref)
        except Exception:  # validate reports it; a draft contract is made from what opens
            continue
        with episode:
            native_of = {v: k for k, v in (getattr(episode, "native", {}) or {}).items()}
            derived = derived or bool(getattr(episode, "derived_clock", False))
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
                    ks = keys[p] = KeyStats(tuple(info.frame_shape), info.dtype, image,
                                            src if src is not None and src != p else None)
                    if features and src in features:
                        names = flat_names(features[src].get("names"))
                        if names and len(info.frame_shape) == 1 and len(names) == info.frame_shape[0]:
                            ks.names = names
                if image or info.dtype not in _NUMERIC or info.frame_shape != ks.shape:
                    continue
                arr = np.asarray(episode.read(p))
                if not arr.size:
                    continue
                arr = arr.reshape(len(arr), -1).astype(np.float64)
                finite = np.where(np.isfinite(arr), arr, np.nan)
                lo, hi = np.nanmin(finite, axis=0), np.nanmax(finite, axis=0)
                ks.lo = lo if ks.lo is None else np.fmin(ks.lo, lo)
                ks.hi = hi if ks.hi is None else np.fmax(ks.hi, hi)
                ks.binary = ks.binary and bool(np.isin(arr[np.isfinite(arr)], (0.0, 1.0)).all())
            try:
                md = parse_metadata(episode.metadata_raw) if episode.metadata_raw else {}
            except ValueError:
                md = {}
            metadata_seen.append({k for k, v in md.items() if v is not None})
            for candidate in ("task", "language_instruction", "language", "task_variant"):
                if language is None and md.get(candidate):
                    language = candidate
    hz = None if derived else _rate(periods)
    if hz is None and fps:
        hz = float(fps)
    text = _render(name or _name(path), inp.format, keys, hz, derived, durations, metadata_seen, language,
                   len(refs), len(inp.refs))
    return Inferred(text, len(refs), inp.format, keys)


_NUMERIC = ("uint8", "uint16", "int8", "int16", "int32", "int64", "float16", "float32", "float64", "bool")


def _name(path: Path) -> str:
    p = Path(path)
    stem = p.name if p.is_dir() else p.stem
    if re.fullmatch(r"\d+\.\d+\.\d+", stem):
        stem = p.parent.name
    return NAME_RE.sub("-", stem) or "dataset"


def _flow(d: dict) -> str:
    parts = []
    for k, v in d.items():
        parts.append(f"{k}: {_scalar(v)}")
    return "{" + ", ".join(parts) + "}"


def _scalar(v) -> str:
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


def _render(name, fmt, keys, hz, derived, durations, metadata_seen, language, sampled, total) -> str:
    lines = [f"# Draft contract inferred by democli from {sampled} of {total} episodes ({fmt}).",
             "# Lines marked CONFIRM are guesses a person must check before production collection.",
             f"contract: {json.dumps(name)}", "version: 0.1.0",
             "robot: {platform: unknown}            # CONFIRM: the robot and end effector"]
    if hz is None:
        lines.append("control_hz: 10                      # CONFIRM: the layout stores no clock; "
                     "set the recording's rate")
    else:
        lines.append(f"control_hz: {hz:g}" + ("                      # CONFIRM: from the layout's declared fps"
                                                if derived else "                      # from the median "
                                                "timestamp step"))
    if durations:
        lo, hi = math.floor(min(durations) * 5) / 10, math.ceil(max(durations) * 2 + 1)
        lines.append(f"duration_s: {{min: {lo:g}, max: {hi:g}}}      # CONFIRM: half the shortest, twice "
                     "the longest sampled episode")
    cameras = sorted(_key_name(p) for p, k in keys.items() if k.image)
    if cameras:
        lines.append("cameras:")
        for cam in cameras:
            lines.append(f"  {cam}: {{model: null, intrinsics: null, extrinsics: null}}   # CONFIRM: camera model")
    for group in ("observations", "actions"):
        lines.append(f"{group}:")
        entries = [(p, k) for p, k in sorted(keys.items()) if p.startswith(group + "/")]
        if not entries:
            lines[-1] = f"{group}: {{}}"
        for p, k in entries:
            spec: dict = {"shape": list(k.shape), "dtype": k.dtype}
            if k.image:
                spec["camera"] = _key_name(p)
            elif k.lo is not None and np.isfinite(k.lo).all() and np.isfinite(k.hi).all():
                if k.binary:
                    spec["range"] = [0.0, 1.0]
                    spec["kind"] = "binary"
                else:
                    lo, hi = float(k.lo.min()), float(k.hi.max())
                    margin = 0.25 * (hi - lo)  # unsampled episodes reach a little further
                    spec["range"] = list(round_out(lo - margin, hi + margin))
            if k.source:
                spec["source"] = k.source
            if k.names:
                spec["names"] = k.names
            comment = "" if k.image else "   # CONFIRM: units and the range's limits"
            lines.append(f"  {_key_name(p)}: {_flow(spec)}{comment}")
    required = sorted(set.intersection(*metadata_seen)) if metadata_seen else []
    lines.append("metadata:")
    lines.append(f"  required: {_scalar(required)}        # fields every sampled episode has")
    if language:
        lines.append(f"  language: {language}")
    lines.append("rules: {}")
    return "\n".join(lines) + "\n"
