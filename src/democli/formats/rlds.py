"""RLDS (TFDS) folders read without TensorFlow: ``dataset_info.json``, ``features.json``,
``<name>-<split>.tfrecord-NNNNN-of-NNNNN``; one ``tf.train.Example`` per episode with the
``steps/...`` features concatenated across steps.

Episodes are ``<split>_NNNNNN`` (record index in shard order across the split) with locator
``split:shard:record``. ``steps/observation/<k>`` is presented as ``observations/<k>``,
``steps/action`` as ``actions/action`` (a dict of actions as ``actions/<k>``), ``steps/reward``
as ``steps/reward`` and ``steps/is_terminal`` as ``steps/done``; the other step
fields (discount, is_first, language_embedding, …) keep their native names
(``steps/reward``) for a contract's ``source:``; ``episode_metadata/*`` and the language
instruction become the episode's metadata. RLDS stores no clock: timestamps are derived.
JPEG images are decoded (Pillow) only when pixels are read. A TFRecord cannot seek to one
record, so the map unit is the shard (``open_many`` reads it once, front to back).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path
from typing import Iterator

import numpy as np

from democli.errors import InputError
from democli.formats.episode import ArrayInfo, Episode, EpisodeRef, step_signal
from democli.formats.protobuf import parse_example
from democli.formats.tfrecord import RecordError, iter_records, scan

SHARD_RE = re.compile(r"^(?P<name>.+)-(?P<split>[^-]+)\.tfrecord-(?P<x>\d+)-of-(?P<y>\d+)$")
# A float step feature that is the recording's clock (seconds): read as the episode's timestamps.
CLOCK_FEATURES = ("steps/timestamp", "steps/observation/timestamp", "steps/observation/timestamp_measured")
SUCCESS_UNKNOWN = -1  # democli's RLDS export: episode_metadata/success 1, 0 or -1 (unknown; metadata.json says so)


def feature_specs(features_json: dict) -> dict[str, dict]:
    """Flattened TFDS features: {'steps/observation/image_0': {kind, shape, dtype}, ...}."""
    out: dict[str, dict] = {}

    def walk(node: dict, prefix: str) -> None:
        if "featuresDict" in node:
            for name, sub in node["featuresDict"]["features"].items():
                walk(sub, f"{prefix}{name}" if not prefix else f"{prefix}/{name}")
        elif "sequence" in node:
            walk(node["sequence"]["feature"], prefix)
        elif "image" in node:
            im = node["image"]
            out[prefix] = {
                "kind": "image",
                "shape": [int(d) for d in im["shape"]["dimensions"]],
                "dtype": im.get("dtype", "uint8"),
                "encoding": im.get("encodingFormat", "png"),
            }
        elif "tensor" in node:
            t = node["tensor"]
            out[prefix] = {
                "kind": "tensor",
                "shape": [int(d) for d in t["shape"].get("dimensions", [])],
                "dtype": t.get("dtype", "float32"),
                "encoding": t.get("encoding", "none"),
            }
        elif "text" in node:
            out[prefix] = {"kind": "text", "shape": [], "dtype": "string"}

    walk(features_json, "")
    return out


def canonical_name(native: str) -> str | None:
    parts = native.split("/")
    if parts[0] != "steps" or len(parts) < 2:
        return None
    if parts[1] == "observation" and len(parts) == 3:
        return f"observations/{parts[2]}"
    if parts[1] == "action":
        return "actions/action" if len(parts) == 2 else f"actions/{parts[2]}"
    if len(parts) == 2:
        return step_signal(parts[1])  # reward, is_terminal: steps/reward, steps/done
    return None


META_LIMIT = 64 << 20  # dataset_info.json, features.json, metadata.json: JSON, never this large
MAX_SHARDS = 100_000  # per split; a bigger shardLengths list is an attack, not a dataset


def _read_json(path: Path, *, required: bool = True):
    """A metadata file of the folder, read as a regular file under a byte limit; a link, FIFO,
    device, oversize, undecodable or too deeply nested file is an InputError naming it."""
    from democli.safepath import read_regular

    try:
        return json.loads(read_regular(path, META_LIMIT, what="RLDS metadata file").decode("utf-8"))
    except FileNotFoundError:
        if not required:
            return None
        raise InputError(f"{path}: cannot read it: no such file") from None
    except InputError as exc:
        raise InputError(f"{path}: cannot read it: {exc.message}", hint=exc.hint) from None
    except RecursionError:
        raise InputError(f"{path}: cannot read it: JSON nested too deeply") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read it: {exc}") from None


def _bad(path: Path, field: str, what: str) -> InputError:
    return InputError(f"{path}: {field} must be {what}", hint="fix or regenerate the RLDS metadata (tfds writes it)")


def _check_info(path: Path, info) -> dict:
    """dataset_info.json with every field democli uses of the type it uses it as; the dataset
    name and split names become shard file names, so each must be one plain file-name part."""
    from democli.safepath import UnsafePath, check_component

    if not isinstance(info, dict):
        raise _bad(path, "the file", "a JSON object")
    name = info.get("name", "")
    if not isinstance(name, str):
        raise _bad(path, "name", "text")
    try:
        if name:
            check_component(name, what="dataset name")
    except UnsafePath as exc:
        raise InputError(f"{path}: {exc.message}") from None
    splits = info.get("splits", [])
    if not isinstance(splits, list):
        raise _bad(path, "splits", "a list")
    for i, split in enumerate(splits):
        if not isinstance(split, dict):
            raise _bad(path, f"splits[{i}]", "an object")
        try:
            check_component(split.get("name"), what=f"splits[{i}].name")
        except UnsafePath as exc:
            raise InputError(f"{path}: {exc.message}") from None
        if "-" in split["name"]:
            raise _bad(path, f"splits[{i}].name", "a name without '-' (it is part of the shard file names)")
        lengths = split.get("shardLengths", [])
        if not isinstance(lengths, list) or len(lengths) > MAX_SHARDS:
            raise _bad(path, f"splits[{i}].shardLengths", f"a list of at most {MAX_SHARDS} record counts")
        for n in lengths:
            if isinstance(n, bool) or not isinstance(n, (int, str)) or not str(n).isdigit() or len(str(n)) > 18:
                raise _bad(path, f"splits[{i}].shardLengths", f"a list of whole record counts, not {n!r:.40}")
    return info


class Layout:
    def __init__(self, root: Path):
        self.root = root
        self.info = _check_info(root / "dataset_info.json", _read_json(root / "dataset_info.json"))
        features = root / "features.json"
        raw = _read_json(features, required=False)
        try:
            self.specs = feature_specs(raw) if raw is not None else {}
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(
                f"{features}: not a TFDS features description ({type(exc).__name__}: {str(exc)[:80]})",
                hint="fix or regenerate it (tfds writes it)",
            ) from None
        except RecursionError:
            raise InputError(f"{features}: features nested too deeply") from None
        self.clock = next(
            (
                k
                for k in CLOCK_FEATURES
                if self.specs.get(k, {}).get("kind") == "tensor"
                and not self.specs[k]["shape"]
                and str(self.specs[k]["dtype"]).startswith("float")
            ),
            None,
        )
        self.metadata = {}
        try:  # tfds's metadata file; democli's export writes control_hz there
            meta = _read_json(root / "metadata.json", required=False)
            self.metadata = meta if isinstance(meta, dict) else {}
        except InputError:
            pass

    @property
    def fps(self) -> float | None:
        hz = self.metadata.get("control_hz", self.metadata.get("fps"))
        ok = isinstance(hz, (int, float)) and not isinstance(hz, bool) and math.isfinite(hz) and hz > 0
        return float(hz) if ok else None

    def shards(self) -> list[dict]:
        """Declared shards (from dataset_info.json) and shard files found, by split then number."""
        name = self.info.get("name", "")
        found: dict[str, dict] = {}
        for p in sorted(self.root.glob("*.tfrecord-*-of-*")):
            m = SHARD_RE.match(p.name)
            if m:
                found[p.name] = {
                    "file": p.name,
                    "split": m.group("split"),
                    "shard": int(m.group("x")),
                    "declared": None,
                }
        for split in self.info.get("splits", []):
            lengths = [int(x) for x in split.get("shardLengths", [])]
            for i, n in enumerate(lengths):
                file = f"{name}-{split['name']}.tfrecord-{i:05d}-of-{len(lengths):05d}"
                entry = found.setdefault(file, {"file": file, "split": split["name"], "shard": i})
                entry["declared"] = n
        return sorted(found.values(), key=lambda s: (s["split"], s["shard"]))


class RLDSEpisode(Episode):
    def __init__(self, ref: EpisodeRef, payload: bytes, specs: dict[str, dict], clock: str | None = None):
        super().__init__(ref)
        self.stored_bytes = len(payload) + 16  # the record as framed in its shard: length, CRCs, payload
        self.derived_clock = clock is None
        self.native: dict[str, str] = {}
        self.hidden: dict[str, ArrayInfo] = {}
        self._values = parse_example(payload)
        steps = None
        for key, value in self._values.items():
            if key.startswith("steps/") and specs.get(key, {}).get("kind") == "image":
                steps = len(value)
                break
        if steps is None:
            first = next((k for k in self._values if k.startswith("steps/is_first")), None)
            steps = len(self._values[first]) if first else 0
        self.steps = steps
        for key, spec in sorted(specs.items()):
            if not key.startswith("steps/") or key not in self._values or spec["kind"] == "text":
                continue
            shape = (steps,) + tuple(spec["shape"])
            dtype = spec["dtype"]
            info = ArrayInfo(shape, dtype, None, spec.get("encoding") if spec["kind"] == "image" else None)
            path = "timestamps" if key == clock else canonical_name(key)
            if key == clock:
                info = ArrayInfo((steps,), "float64")
            if path is None:
                self.hidden[key] = info
                self.native[key] = key
            else:
                self.arrays[path] = info
                self.native[key] = path
        self._native_of = {v: k for k, v in self.native.items()}
        meta: dict = {}
        for key, value in sorted(self._values.items()):
            if key.startswith("episode_metadata/"):
                name = key.split("/", 1)[1]
                meta[name] = _scalar(value)
                if specs.get(key, {}).get("dtype") == "bool" and isinstance(meta[name], int):
                    meta[name] = bool(meta[name])  # booleans travel as int64
        if isinstance(meta.get("success"), int) and not isinstance(meta["success"], bool):
            meta["success"] = None if meta["success"] == SUCCESS_UNKNOWN else bool(meta["success"])
        instr = self._values.get("steps/language_instruction")
        if instr:
            meta["language_instruction"] = instr[0].decode("utf-8", "replace")
        self.metadata_raw = json.dumps(meta, sort_keys=True)
        self._specs = specs

    def _raw(self, path: str):
        return self._values[self._native_of[path]]

    def read(self, path: str) -> np.ndarray:
        return self.read_slice(path, 0, self.steps)

    def read_slice(self, path: str, start: int, stop: int) -> np.ndarray:
        info = self.arrays.get(path) or self.hidden[path]
        value = self._raw(path)
        if info.compression is not None:
            from democli.formats.aloha import decode_jpeg

            frames = [decode_jpeg(v) for v in value[start:stop]]
            return np.stack(frames) if frames else np.zeros((0,) + info.frame_shape, dtype=info.dtype)
        arr = np.asarray(value)
        if path == "timestamps":
            return arr.astype(np.float64)[start:stop]
        dtype = np.bool_ if info.dtype == "bool" else np.dtype(info.dtype)
        arr = arr.reshape(info.shape).astype(dtype, copy=False)
        return arr[start:stop]

    def frame_digests(self, path: str) -> list[str] | None:
        """A digest of each frame's encoded bytes: a stream that never varies shows without decoding."""
        info = self.arrays.get(path)
        if info is None or info.compression is None:
            return None
        return [hashlib.blake2b(v, digest_size=8).hexdigest() for v in self._raw(path)]

    def content_parts(self):
        """The record's features in a fixed order, for a content hash (encoded bytes, not pixels)."""
        for key in sorted(self._values):
            yield key, self._values[key]


class BrokenRecord(Episode):
    """A record whose payload fails its CRC: reported (F207), never parsed."""

    def __init__(self, ref: EpisodeRef, error: Exception):
        super().__init__(ref)
        self.error = error


def _scalar(value):
    if isinstance(value, list):
        items = [v.decode("utf-8", "replace") for v in value]
        return items[0] if len(items) == 1 else items
    items = np.asarray(value).tolist()
    return items[0] if len(items) == 1 else items


def _layout(root: Path, rel: str) -> Layout:
    return _layouts(str((root / rel).parent))


_LAYOUTS: dict[str, Layout] = {}


def _layouts(folder: str) -> Layout:
    if folder not in _LAYOUTS:
        _LAYOUTS.clear()
        _LAYOUTS[folder] = Layout(Path(folder))
    return _LAYOUTS[folder]


def _record_index(ref: EpisodeRef) -> int:
    return int(ref.locator.rsplit(":", 1)[1])


def open_rlds(root: Path, ref: EpisodeRef) -> Episode:
    episode = next(open_many_rlds(root, [ref]))
    if isinstance(episode, BrokenRecord):
        raise episode.error
    return episode


def open_many_rlds(root: Path, refs: list[EpisodeRef]) -> Iterator[Episode]:
    """The episodes of one shard, reading it once from front to back."""
    path = root / refs[0].path
    layout = _layout(root, refs[0].path)
    wanted = {_record_index(ref): ref for ref in refs}
    for index, payload in iter_records(path):
        ref = wanted.pop(index, None)
        if ref is None:
            continue
        if isinstance(payload, RecordError):
            yield BrokenRecord(ref, payload)
        else:
            yield RLDSEpisode(ref, payload, layout.specs, layout.clock)
        if not wanted:
            return
    if wanted:
        raise RecordError(f"records {sorted(wanted)} of {refs[0].path} cannot be reached")


def list_rlds(path: Path, one_file: bool):
    from democli.formats import Listing, episode_id
    from democli.formats.detect import rlds_root
    from democli.safepath import walk_files

    root = rlds_root(path)
    layout = Layout(root)
    refs, shards, outside = [], [], []
    counters: dict[str, int] = {}
    links_out = set(walk_files(root)[1])  # the listing every format shares: links out are never read
    for s in layout.shards():
        file = root / s["file"]
        entry = dict(s)
        if s["file"] in links_out:
            # F108 for each record it declares (the ids after it keep their numbers), or for the
            # file itself when dataset_info.json declares none; F206 does not count it.
            entry.update(link_out=True, records=0)
            shards.append(entry)
            n = counters.get(s["split"], 0)
            declared = s.get("declared") or 0
            outside += [(f"{s['split']}_{n + k:06d}", s["file"]) for k in range(declared)] or [
                (episode_id(s["file"]), s["file"])
            ]
            counters[s["split"]] = n + declared
            continue
        if not file.is_file():
            entry.update(missing=True, records=0)
            shards.append(entry)
            continue
        records, error = scan(file)
        entry.update(records=len(records), framing_error=error)
        shards.append(entry)
        for r in records:
            n = counters.get(s["split"], 0)
            counters[s["split"]] = n + 1
            refs.append(EpisodeRef(f"{s['split']}_{n:06d}", s["file"], f"{s['split']}:{s['shard']}:{r.index}", "rlds"))
    support = tuple(n for n in ("dataset_info.json", "features.json") if (root / n).is_file())
    facts = {"format": "rlds", "derived_clock": layout.clock is None, "shards": shards}
    if layout.fps is not None:
        facts["fps"] = layout.fps
    return Listing(tuple(refs), support, facts, root, tuple(outside))


def _reader():
    from democli.formats import Reader

    return Reader("rlds", open_rlds, list_rlds, unit="source", open_many=open_many_rlds)


READER = _reader()
