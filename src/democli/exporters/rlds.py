"""RLDS as a TFDS folder, written without TensorFlow.

    OUT/<name>/<version>/dataset_info.json   name, version, splits [{name, shardLengths, numBytes,
                                             filepathTemplate}], fileFormat, description, releaseNotes
    OUT/<name>/<version>/features.json       the FeaturesDict tree as tfds writes it
    OUT/<name>/<version>/<name>-<split>.tfrecord-NNNNN-of-NNNNN

One ``tf.train.Example`` per episode; ``steps/...`` values concatenated across steps (images
one PNG per step), booleans as int64, text as bytes; TFRecord framing with masked CRC32C.
``dataset_info.json`` carries only keys tfds knows: it refuses unknown ones. ``<name>`` is
snake_case because older ``tfds.builder`` name parsing refuses dashes.
"""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np

from democli.annotations.sidecar import export_fields, frame_labels, subtasks_json
from democli.exporters import EpisodeInfo, Exporter, Job, Mismatch, step_drops, success_of
from democli.exporters.lerobot import png_frames
from democli.exporters.vectors import read_frames
from democli.formats.protobuf import encode_example
from democli.formats.tfrecord import masked_crc
from democli.stages.export import EncodeTask

TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
SHARD_EPISODES = 64  # at most this many episodes per shard ...
MIN_SHARDS = 4  # ... and at least this many shards (when there are episodes enough), to shuffle
META_TEXT = ("episode_id", "task_id", "task_variant", "operator_id", "session_id", "object_id", "environment_config")
CLS = "tensorflow_datasets.core.features."
SUCCESS_UNKNOWN = -1
METADATA = "metadata.json"  # beside dataset_info.json: what tfds's metadata file holds; tfds ignores unknown keys
ANNOTATION_TEXT = ("success_source", "failure_mode", "subtasks", "subtasks_set_by")


def snake(name: str) -> str:
    s = re.sub(r"[^0-9a-zA-Z]+", "_", name).strip("_").lower()
    return s if s and s[0].isalpha() else f"d_{s}"


def version_of(job: Job) -> str:
    v = str(job.contract.version)
    return v if re.fullmatch(r"\d+\.\d+\.\d+", v) else "1.0.0"


def _tensor(shape, dtype: str, cls: str = "tensor_feature.Tensor") -> dict:
    shp = {"dimensions": [str(int(d)) for d in shape]} if shape else {}
    return {"pythonClassName": CLS + cls, "tensor": {"shape": shp, "dtype": dtype, "encoding": "none"}}


def _scalar(dtype: str) -> dict:
    return _tensor((), dtype, "scalar.Scalar")


def _text() -> dict:
    return {"pythonClassName": CLS + "text_feature.Text", "text": {}}


def _image(shape) -> dict:
    return {
        "pythonClassName": CLS + "image_feature.Image",
        "image": {"shape": {"dimensions": [str(int(d)) for d in shape]}, "dtype": "uint8", "encodingFormat": "png"},
    }


def _dict(features: dict) -> dict:
    return {"pythonClassName": CLS + "features_dict.FeaturesDict", "featuresDict": {"features": features}}


def features_json(job: Job) -> dict:
    lay = job.layout
    obs = {"state": _tensor((lay.state_dim,), "float32"), "timestamp_measured": _scalar("float32")}
    for cam in lay.cameras:
        obs[cam] = _image(lay.image_shapes[cam])
    steps = _dict(
        {
            "observation": _dict(obs),
            "action": _tensor((lay.action_dim,), "float32"),
            "reward": _scalar("float32"),
            "discount": _scalar("float32"),
            "is_first": _scalar("bool"),
            "is_last": _scalar("bool"),
            "is_terminal": _scalar("bool"),
            "language_instruction": _text(),
        }
    )
    meta = {k: _text() for k in META_TEXT}
    meta["success"] = _scalar("int32")  # 1 true, 0 false, -1 unknown (a bool cannot say unknown)
    if annotated(job):  # docs/annotations.md: only exports of annotated versions grow these
        for k in ANNOTATION_TEXT:
            meta[k] = _text()
        steps["featuresDict"]["features"]["subtask"] = _text()
    return _dict(
        {
            "steps": {
                "pythonClassName": CLS + "dataset_feature.Dataset",
                "sequence": {"feature": steps, "length": "-1"},
            },
            "episode_metadata": _dict(meta),
        }
    )


def annotated(job: Job) -> bool:
    """Whether any exported episode has an annotation sidecar (then every episode gets the fields);
    looked up once per process (each episode's encoding asks)."""
    if "rlds_annotated" not in job.extra:
        job.extra["rlds_annotated"] = any((job.root / "annotations" / f"{e.id}.json").is_file() for e in job.episodes)
    return bool(job.extra["rlds_annotated"])


def _text_bytes(v) -> bytes:
    return ("" if v is None else str(v)).encode("utf-8")


def encode_episode(job: Job, info: EpisodeInfo, episode) -> bytes:
    lay = job.layout
    fr = read_frames(episode, lay)
    n = fr.frames
    last = np.zeros(n, dtype=np.int64)
    if n:
        last[-1] = 1
    first = np.zeros(n, dtype=np.int64)
    if n:
        first[0] = 1
    fields = export_fields(job.root, info.id, fr.metadata) if annotated(job) else None
    success = success_of(job.root, info.id, fr.metadata)
    # The last step's reward: 1 success, 0 failure, NaN unknown (never 0 for a missing label).
    reward = last.astype(np.float32) * (np.float32("nan") if success is None else np.float32(success))
    reward[:-1] = 0.0
    terminal = last
    if "reward" in fr.steps:  # the source's own per-step reward and done, as they are
        reward = fr.steps["reward"].astype(np.float32)
    if "done" in fr.steps:
        terminal = fr.steps["done"].astype(np.int64)
    feats: dict[str, Any] = {
        "steps/observation/state": fr.state.reshape(-1),
        "steps/observation/timestamp_measured": fr.measured.astype(np.float32),
        "steps/action": fr.action.reshape(-1),
        "steps/reward": reward,
        "steps/discount": np.ones(n, dtype=np.float32),
        "steps/is_first": first,
        "steps/is_last": last,
        "steps/is_terminal": terminal,
        "steps/language_instruction": [fr.task.encode("utf-8")] * n,
        "episode_metadata/episode_id": [info.id.encode("utf-8")],
        "episode_metadata/success": np.asarray([SUCCESS_UNKNOWN if success is None else int(success)], dtype=np.int64),
    }
    for k in META_TEXT[1:]:
        feats[f"episode_metadata/{k}"] = [_text_bytes(fr.metadata.get(k))]
    if annotated(job):
        f = fields or {
            "success_source": None,
            "failure_mode": fr.metadata.get("failure_mode"),
            "segments": [],
            "segments_set_by": None,
        }
        feats["episode_metadata/success_source"] = [_text_bytes(f["success_source"])]
        feats["episode_metadata/failure_mode"] = [_text_bytes(f["failure_mode"])]
        feats["episode_metadata/subtasks"] = [subtasks_json(f["segments"]).encode("utf-8")]
        feats["episode_metadata/subtasks_set_by"] = [_text_bytes(f["segments_set_by"])]
        feats["steps/subtask"] = [x.encode("utf-8") for x in frame_labels(f["segments"], n)]
    for path, cam in lay.images:
        feats[f"steps/observation/{cam}"] = png_frames(np.asarray(episode.read(path)))
    return encode_example(feats)


def encode(job: Job, task: EncodeTask, episode) -> dict[str, Any]:
    """One episode as its framed TFRecord record (runs in a worker; ``write`` writes them in order)."""
    return {"record": _record(encode_episode(job, task.info, episode))}


def _record(payload: bytes) -> bytes:
    header = struct.pack("<Q", len(payload))
    return header + struct.pack("<I", masked_crc(header)) + payload + struct.pack("<I", masked_crc(payload))


def write(job: Job, out: Path, episodes: list[EpisodeInfo]) -> dict[str, dict[str, Any]]:
    name, version = snake(job.name), version_of(job)
    root = out / name / version
    root.mkdir(parents=True, exist_ok=True)
    places: dict[str, dict[str, Any]] = {}
    splits = []
    index = 0
    by_split = {split: [e for e in episodes if e.split == split] for split in ("train", "val", "test")}
    ordered = [e for split in ("train", "val", "test") for e in by_split[split]]  # the export order, by split
    records = job.encoded("rlds", [EncodeTask(i, info) for i, info in enumerate(ordered)])
    for split in ("train", "val", "test"):
        eps = by_split[split]
        if not eps:
            continue
        shards = min(len(eps), max(MIN_SHARDS, -(-len(eps) // SHARD_EPISODES)))
        lengths = [0] * shards
        nbytes = 0
        handles = [open(root / f"{name}-{split}.tfrecord-{s:05d}-of-{shards:05d}", "wb") for s in range(shards)]
        try:
            for i, info in enumerate(eps):
                shard = i * shards // len(eps)
                data = next(records)["record"]
                handles[shard].write(data)
                nbytes += len(data)
                places[info.id] = {
                    "index": index,
                    "split": split,
                    "shard": shard,
                    "record": lengths[shard],
                    "locator": f"{split}:{shard}:{lengths[shard]}",
                    "split_index": i,
                }
                lengths[shard] += 1
                index += 1
        finally:
            for h in handles:
                h.close()
        splits.append(
            {
                "name": split,
                "shardLengths": [str(n) for n in lengths],
                "numBytes": str(nbytes),
                "filepathTemplate": TEMPLATE,
            }
        )
    info = {
        "name": name,
        "version": version,
        "fileFormat": "tfrecord",
        "splits": splits,
        "description": f"{job.name} exported by democli from contract {job.contract.name} "
        f"{job.contract.version} at {job.layout.hz:g} Hz (metadata.json: control_hz); "
        "see README.md beside this folder.",
        "releaseNotes": {version: "exported by democli"},
    }
    (root / "dataset_info.json").write_text(json.dumps(info, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    (root / METADATA).write_text(json.dumps(metadata_of(job), indent=2, sort_keys=True) + "\n", encoding="utf-8")
    (root / "features.json").write_text(
        json.dumps(features_json(job), indent=2, sort_keys=True) + "\n", encoding="utf-8"
    )
    return places


def metadata_of(job: Job) -> dict[str, Any]:
    """What RLDS features cannot say: the rate, the robot, the dimension names, what success -1 means."""
    lay = job.layout
    return {
        "control_hz": lay.hz,
        "robot_type": job.extra.get("robot_type"),
        "state_names": lay.state_names,
        "action_names": lay.action_names,
        "success": {"1": True, "0": False, str(SUCCESS_UNKNOWN): None},
        "reward": "the source's per-step reward (and is_terminal its done) where it has one; else 1 on the "
        "last step of a successful episode, 0 of a failed one, NaN when success is unknown",
        "clock": "steps/observation/timestamp_measured: seconds since the episode's first frame",
    }


def drops(job: Job) -> list[dict]:
    out = step_drops(job, ("reward", "done"), "RLDS steps hold reward and is_terminal, not a per-step success")
    if any(success_of(job.root, e.id, e.metadata) is None and "reward" not in e.steps for e in job.episodes):
        out.append(
            {
                "field": "steps/reward",
                "reason": "an episode of unknown success has episode_metadata/success "
                "-1 and a NaN reward on its last step (metadata.json)",
            }
        )
    return out


# -- verification with tensorflow-datasets ---------------------------------------------------------


def _dataset_dirs(out: Path) -> list[Path]:
    return sorted(p.parent for p in Path(out).glob("**/dataset_info.json"))


def _stack(items: list) -> Any:
    """tfds yields steps as a nested dataset of per-step dicts; stack each leaf across steps."""
    if items and isinstance(items[0], dict):
        return {k: _stack([it[k] for it in items]) for k in items[0]}
    return np.asarray(items)


def _compare(eid: str, got: dict, src, images: dict) -> int:
    want = src.frames(eid)
    steps = _stack(list(got["steps"]))
    state, action = steps["observation"]["state"], steps["action"]
    if len(state) != want.frames:
        raise Mismatch("steps", eid, None, f"tfds has {len(state)} steps, the source {want.frames}")
    for key, a, b in (("steps/observation/state", state, want.state), ("steps/action", action, want.action)):
        bad = np.flatnonzero(~(a == b).all(axis=1)) if a.shape == b.shape else [0]
        if len(bad):
            raise Mismatch(key, eid, int(bad[0]), f"tfds {a[bad[0]].tolist()} != source {b[bad[0]].tolist()}")
    m = steps["observation"]["timestamp_measured"]
    bad = np.flatnonzero(m != want.measured.astype(np.float32))
    if len(bad):
        raise Mismatch("steps/observation/timestamp_measured", eid, int(bad[0]))
    for cam, frames in images.items():
        a = steps["observation"][cam]
        bad = np.flatnonzero(~(a == frames).reshape(len(a), -1).all(axis=1)) if a.shape == frames.shape else [0]
        if len(bad):
            raise Mismatch(f"steps/observation/{cam}", eid, int(bad[0]))
    for signal, key in (("reward", "reward"), ("done", "is_terminal")):  # the source's own, where it has them
        if signal in want.steps:
            theirs = want.steps[signal].astype(np.float32 if signal == "reward" else bool)
            bad = np.flatnonzero(np.asarray(steps[key]) != theirs)
            if len(bad):
                raise Mismatch(
                    f"steps/{key}", eid, int(bad[0]), f"tfds {steps[key][bad[0]]} != source {theirs[bad[0]]}"
                )
    first = steps["is_first"]
    if not first[0] or first[1:].any() or not steps["is_last"][-1] or steps["is_last"][:-1].any():
        raise Mismatch("steps/is_first|is_last", eid, None)
    instr = steps["language_instruction"]
    for i, t in enumerate(instr):
        if t.decode("utf-8") != want.task:
            raise Mismatch("steps/language_instruction", eid, i, f"{t!r} != {want.task!r}")
    if got["episode_metadata"]["episode_id"].decode("utf-8") != eid:
        raise Mismatch("episode_metadata/episode_id", eid, None)
    success = success_of(src.root, eid, want.metadata)
    code = SUCCESS_UNKNOWN if success is None else int(success)
    if int(got["episode_metadata"]["success"]) != code:
        raise Mismatch("episode_metadata/success", eid, None, f"{got['episode_metadata']['success']} != {code}")
    return want.frames


def verify(out: Path, source: Path) -> dict:
    """Read ``out`` with ``tfds.builder_from_directory`` (and ``tfds.builder``) and compare every value."""
    from democli.exporters import consumer

    with consumer("tensorflow-datasets", "pip install 'democli[rlds]'"):
        import tensorflow_datasets as tfds
    from democli.exporters.check import SourceEpisodes

    src = SourceEpisodes(source, export=out)
    checked = {"datasets": 0, "episodes": 0, "frames": 0, "splits": []}
    for ddir in _dataset_dirs(out):
        top = ddir.parent.parent
        emap = json.loads((top / "episode_map.json").read_text(encoding="utf-8"))["episodes"]
        builder = tfds.builder_from_directory(str(ddir))
        for split in builder.info.splits:
            ids = {k for k, v in emap.items() if v["split"] == split}
            ds = tfds.as_numpy(builder.as_dataset(split=split, shuffle_files=False))
            # Each episode is matched by its episode_metadata/episode_id, not by its place: with more
            # than one shard, tfds interleaves the shards' records (16 from each in turn) even unshuffled.
            seen: set[str] = set()
            for got in ds:
                eid = got["episode_metadata"]["episode_id"].decode("utf-8")
                if eid not in ids or eid in seen:
                    why = "a second time" if eid in seen else "but the export map does not list it in this split"
                    raise Mismatch(f"split {split}", eid, None, f"tfds yields episode {eid} {why}")
                seen.add(eid)
                checked["frames"] += _compare(eid, got, src, src.images(eid))
            if seen != ids:
                missing = sorted(ids - seen)
                raise Mismatch(
                    f"split {split}",
                    missing[0],
                    None,
                    f"tfds yields {len(seen)} episodes, the export map has {len(ids)}",
                )
            checked["episodes"] += len(seen)
            checked["splits"].append(split)
        # The registry-free lookup by name, and percent slicing, as training code uses them.
        named = tfds.builder(ddir.parent.name, data_dir=str(top), version=ddir.name)
        first_split = next(iter(builder.info.splits))
        total = builder.info.splits[first_split].num_examples
        half = sum(1 for _ in named.as_dataset(split=f"{first_split}[:50%]"))
        if not 0 < half <= total:
            raise Mismatch(f"{first_split}[:50%]", "-", None, f"{half} episodes of {total}")
        checked["datasets"] += 1
    return checked


EXPORTER = Exporter(
    "rlds",
    write,
    "RLDS episodes in a TFDS folder (TFRecord shards, PNG images)",
    "tensorflow-datasets builder_from_directory",
    verify=verify,
    extra="rlds",
    requires=("tensorflow_datasets", "tensorflow"),
    distribution="tensorflow-datasets",
    checks=(
        "builder_from_directory(...).as_dataset per split: every step's state, action, "
        "timestamp_measured, images, is_first/is_last, language_instruction and the "
        "episode's id and success equal the source",
        "tfds.builder by name and a percent slice",
    ),
    drops=drops,
    encode=encode,
)
