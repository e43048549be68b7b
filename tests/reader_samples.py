"""Small foreign-layout inputs built by tests: LeRobot copies, RLDS shards, robomimic and ALOHA files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np

from conftest import shared_data
from democli.formats.protobuf import encode_example
from democli.formats.tfrecord import write_records

REACHY = "lerobot/reachy2_apple_storage_v30"


def lerobot_clean(tmp_path: Path) -> Path:
    """The real v3.0 sample with its known defects repaired: totals, splits, and a video file put in place."""
    folder = tmp_path / "reachy"
    shutil.copytree(shared_data(REACHY), folder)
    for p in folder.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    info_path = folder / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["total_frames"] = 899
    info["splits"] = {"train": "0:3"}
    info_path.write_text(json.dumps(info, indent=2))
    video = folder / "videos" / "observation.image" / "chunk-000" / "file-000.mp4"
    write_video(video, frames=899, fps=info["fps"])
    return folder


def write_video(path: Path, *, frames: int, fps: int, size: tuple[int, int] = (32, 24)) -> Path:
    """A real (tiny) MP4 with exactly ``frames`` frames at ``fps``, encoded with PyAV."""
    import av
    import numpy as np

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=fps)
        stream.width, stream.height = size
        stream.pix_fmt = "yuv420p"
        for i in range(frames):
            image = np.full((size[1], size[0], 3), i % 256, dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def edit_info(folder: Path, fn) -> None:
    path = folder / "meta" / "info.json"
    info = json.loads(path.read_text())
    fn(info)
    path.write_text(json.dumps(info, indent=2))


RLDS_FEATURES = {
    "featuresDict": {
        "features": {
            "steps": {
                "sequence": {
                    "feature": {
                        "featuresDict": {
                            "features": {
                                "observation": {
                                    "featuresDict": {
                                        "features": {
                                            "state": {
                                                "tensor": {
                                                    "shape": {"dimensions": ["3"]},
                                                    "dtype": "float32",
                                                    "encoding": "none",
                                                }
                                            },
                                            "image": {
                                                "image": {
                                                    "shape": {"dimensions": ["8", "8", "3"]},
                                                    "dtype": "uint8",
                                                    "encodingFormat": "jpeg",
                                                }
                                            },
                                        }
                                    }
                                },
                                "action": {
                                    "tensor": {"shape": {"dimensions": ["2"]}, "dtype": "float32", "encoding": "none"}
                                },
                                "is_first": {"tensor": {"shape": {}, "dtype": "bool", "encoding": "none"}},
                                "language_instruction": {"text": {}},
                            }
                        }
                    },
                    "length": "-1",
                }
            },
            "episode_metadata": {"featuresDict": {"features": {"file_path": {"text": {}}}}},
        }
    }
}


def jpeg(seed: int) -> bytes:
    import io

    from PIL import Image

    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def rlds_episode(seed: int, steps: int = 6) -> tuple[bytes, dict]:
    rng = np.random.default_rng(seed)
    state = rng.normal(size=(steps, 3)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(steps, 2)).astype(np.float32)
    images = [jpeg(seed * 100 + i) for i in range(steps)]
    payload = encode_example(
        {
            "steps/observation/state": state.ravel(),
            "steps/observation/image": images,
            "steps/action": action.ravel(),
            "steps/is_first": np.array([1] + [0] * (steps - 1)),
            "steps/language_instruction": [b"pick the cup"] * steps,
            "episode_metadata/file_path": [f"ep{seed}.npy".encode()],
        }
    )
    return payload, {"state": state, "action": action, "images": images}


def rlds_folder(tmp_path: Path, per_split: dict[str, int], declared: dict[str, int] | None = None) -> tuple[Path, dict]:
    folder = tmp_path / "rlds" / "toy" / "1.0.0"
    folder.mkdir(parents=True)
    truth = {}
    splits = []
    seed = 0
    for split, n in per_split.items():
        payloads = []
        for i in range(n):
            payload, arrays = rlds_episode(seed)
            truth[f"{split}_{i:06d}"] = arrays
            payloads.append(payload)
            seed += 1
        write_records(folder / f"toy-{split}.tfrecord-00000-of-00001", payloads)
        splits.append(
            {
                "name": split,
                "shardLengths": [str((declared or per_split)[split])],
                "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
            }
        )
    (folder / "dataset_info.json").write_text(
        json.dumps({"name": "toy", "fileFormat": "tfrecord", "splits": splits, "version": "1.0.0"})
    )
    (folder / "features.json").write_text(json.dumps(RLDS_FEATURES))
    return folder, truth


def robomimic_file(
    path: Path, episodes: list, *, first: int = 0, total: int | None = None, masks: dict[str, list[str]] | None = None
) -> Path:
    """Synthetic episodes written in robomimic's layout: /data/demo_N/{obs/<key>, actions}."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        count = 0
        for i, ep in enumerate(episodes):
            g = data.create_group(f"demo_{first + i}")
            for key in sorted(ep.observations):
                g.create_dataset(f"obs/{key}", data=ep.observations[key])
            actions = np.concatenate(
                [ep.actions[k].reshape(len(ep.timestamps), -1) for k in sorted(ep.actions)], axis=1
            )
            g.create_dataset("actions", data=actions)
            g.attrs["num_samples"] = len(actions)
            count += len(actions)
        data.attrs["total"] = count if total is None else total
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1})
        for key, demos in (masks or {}).items():
            f.create_dataset(f"mask/{key}", data=np.array([d.encode() for d in demos]))
    return path


def aloha_file(path: Path, ep, *, compressed: bool = False) -> Path:
    """A synthetic episode in ACT/ALOHA's layout; its joint positions become qpos."""
    import io

    from PIL import Image

    with h5py.File(path, "w") as f:
        f.attrs["sim"] = True
        q = ep.observations["joint_positions"]
        f.create_dataset("observations/qpos", data=q)
        f.create_dataset("observations/qvel", data=np.gradient(q, axis=0))
        actions = np.concatenate([ep.actions[k].reshape(len(q), -1) for k in sorted(ep.actions)], axis=1)
        f.create_dataset("action", data=actions)
        image = ep.observations["image_wrist"]
        if compressed:
            encoded = []
            for frame in image:
                buf = io.BytesIO()
                Image.fromarray(frame).save(buf, format="JPEG", quality=90)
                encoded.append(np.frombuffer(buf.getvalue(), dtype=np.uint8))
            width = max(len(e) for e in encoded)
            padded = np.zeros((len(encoded), width), dtype=np.uint8)
            for i, e in enumerate(encoded):
                padded[i, : len(e)] = e
            f.create_dataset("observations/images/wrist", data=padded)
            f.create_dataset("compress_len", data=np.array([[len(e) for e in encoded]]))
        else:
            f.create_dataset("observations/images/wrist", data=image)
    return path
