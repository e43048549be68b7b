"""Load a democli LeRobot export with lerobot itself and compare every value with the source.

    python interop/check_lerobot.py EXPORT SOURCE_VERSION

Runs in the lerobot venv (make interop-venvs). Exits 1 naming key, episode and frame at the
first mismatch (a downsampled or resized export is compared with the source read as export.json
says: every k-th frame, cameras resized). Then runs ``lerobot-edit-dataset`` split and delete_episodes on a copy of the
export and loads their outputs, so lerobot's own tools accept it too.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def edit_dataset(root: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    exe = Path(sys.executable).parent / "lerobot-edit-dataset"
    n = json.loads((root / "meta" / "info.json").read_text())["total_episodes"]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "src"
        shutil.copytree(root, work)
        half = list(range(n // 2))
        splits = json.dumps({"a": half, "b": list(range(n // 2, n))})
        cmd = [
            str(exe),
            "--repo_id",
            "democli/export",
            "--root",
            str(work),
            "--new_root",
            f"{tmp}/split",
            "--operation.type",
            "split",
            "--operation.splits",
            splits,
        ]
        print("$", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        for name, count in (("a", len(half)), ("b", n - len(half))):
            ds = LeRobotDataset(f"democli/export_{name}", root=f"{tmp}/split/{name}")
            assert ds.num_episodes == count, f"split {name}: {ds.num_episodes} episodes, expected {count}"
            ds[len(ds) - 1]
        cmd = [
            str(exe),
            "--repo_id",
            "democli/export",
            "--root",
            str(work),
            "--new_repo_id",
            "democli/fewer",
            "--new_root",
            f"{tmp}/fewer",
            "--operation.type",
            "delete_episodes",
            "--operation.episode_indices",
            "[0]",
        ]
        print("$", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        ds = LeRobotDataset("democli/fewer", root=f"{tmp}/fewer")
        assert ds.num_episodes == n - 1, f"delete_episodes left {ds.num_episodes} episodes, expected {n - 1}"
        ds[0]
    print(f"lerobot-edit-dataset split and delete_episodes ran on {root}")


def check_rate_and_size(root: Path) -> None:
    """An export with --fps or --image-size: lerobot's own fps, feature shapes and decoded frames say
    the rate and size export.json records (the values were compared with the source read the same way)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    doc = json.loads(((root if (root / "export.json").is_file() else root.parent) / "export.json").read_text())
    size, fps = doc.get("image_size"), doc["rate"]["fps"]
    if doc["rate"]["every"] == 1 and not size:
        return
    ds = LeRobotDataset("democli/export", root=root)
    assert ds.fps == fps, f"lerobot reads fps {ds.fps}, the export says {fps}"
    item = ds[len(ds) - 1]
    for key in ds.meta.camera_keys:
        h, w, c = ds.meta.features[key]["shape"]
        if size:
            assert [h, w] == size["size"], f"{key}: lerobot's feature shape {h}x{w}, the export says {size['size']}"
        assert tuple(item[key].shape) == (c, h, w), f"{key}: lerobot decodes {tuple(item[key].shape)}"
    print(f"lerobot reads {root} at {ds.fps} Hz" + (f", cameras {size['size'][0]}x{size['size'][1]}" if size else ""))


def main(argv: list[str]) -> int:
    if len(argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    from democli.exporters.lerobot import verify

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _common import run

    code = run("lerobot LeRobotDataset", verify, argv, __doc__)
    if code:
        return code
    out = Path(argv[1])
    roots = (
        [out]
        if (out / "meta" / "info.json").is_file()
        else [out / s for s in ("train", "val", "test") if (out / s / "meta").is_dir()]
    )
    biggest = max(roots, key=lambda r: json.loads((r / "meta" / "info.json").read_text())["total_episodes"])
    for root in roots:
        check_rate_and_size(root)
    edit_dataset(biggest)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
