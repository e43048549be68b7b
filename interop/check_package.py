"""An export's own load_dataset.py and visualize_episodes.ipynb, run in the package venv
(torch 2.13.0, nbclient), against democli's loader on the source version.

    python interop/check_package.py EXPORT_DIR SOURCE_VERSION

- load_dataset.py runs as a script and imports nothing of democli;
- for every split, every stored state and action equals the source's, the items at both ends
  and in the middle of every episode (observation history, action chunk, padding masks,
  camera frames, normalised by stats.json) equal democli.loader.EpisodeDataset's on the
  source (video frames: within democli's video tolerance per frame), and make_loader's batches have the documented shapes;
- the notebook executes headless (nbclient) and its outputs hold five figures.
"""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

CHUNK, HISTORY, BATCH = 5, 3, 4
ATOL = 1e-6


def fail(msg: str) -> int:
    print(f"FAIL package: {msg}")
    return 1


def load_module(folder: Path):
    spec = importlib.util.spec_from_file_location("load_dataset", folder / "load_dataset.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def standalone(folder: Path) -> str | None:
    code = (
        "import runpy, sys\nsys.argv = ['load_dataset.py', '--batch-size', '2']\n"
        "try:\n    runpy.run_path('load_dataset.py', run_name='__main__')\nexcept SystemExit as e:\n"
        "    assert not e.code, e.code\n"
        "bad = sorted(m for m in sys.modules if m == 'democli' or m.startswith('democli.'))\n"
        "assert not bad, f'load_dataset.py imported {bad}'\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=folder, capture_output=True, text=True)
    return None if r.returncode == 0 else (r.stdout + r.stderr)[-2000:]


def sample(starts, lengths) -> list[int]:
    """Items at both ends of every episode (where the windows pad) and in its middle."""
    out = []
    for start, n in zip(starts, lengths):
        ts = {0, 1, HISTORY - 1, HISTORY, n // 2, *range(max(0, n - CHUNK - 1), n)}
        out += [int(start) + t for t in sorted(ts) if 0 <= t < n]
    return out


def compare(folder: Path, source: Path) -> tuple[int, str | None]:
    import torch

    from democli.exporters.check import SourceEpisodes
    from democli.loader import EpisodeDataset as Reference

    mod = load_module(folder)
    src = SourceEpisodes(source)
    places = json.loads((folder / "episode_map.json").read_text())["episodes"]
    info = folder / "meta" / "info.json"
    lossy = info.is_file() and bool(json.loads(info.read_text()).get("video_path"))
    checked = 0
    for split in sorted({p["split"] for p in places.values()}):
        got = mod.EpisodeDataset(folder, split=split, chunk_size=CHUNK, history=HISTORY)
        want = Reference(source, split=split, chunk=CHUNK, history=HISTORY, normalize=True)
        if [e[0] for e in got.episodes] != [r.id for r in want.refs]:
            return checked, f"{folder}: split {split} episodes differ from the source's"
        if len(got) != len(want):
            return checked, f"{folder}: split {split} has {len(got)} items, the source {len(want)}"
        for e, (eid, _place) in enumerate(got.episodes):  # every stored value, every frame
            raw, frames = got.episode(e, normalize=False), src.frames(eid)
            for key, a, b in (("state", raw["state"], frames.state), ("action", raw["action"], frames.action)):
                if not np.array_equal(a, b):
                    return checked, f"stored {key}, episode {eid}: differs from the source"
        for i in sample(got.starts[:-1], got.lengths):  # windows, padding, normalisation, frames
            a, b = got[i], want[i]
            for key in ("observation.state", "action"):
                if not np.allclose(a[key].numpy(), b[key].numpy(), atol=ATOL, rtol=0):
                    d = float(np.abs(a[key].numpy() - b[key].numpy()).max())
                    return checked, f"{key}, episode {a['episode']}, frame {a['frame_index']}: differs by {d:.3g}"
            for key in ("observation_pad", "action_pad"):
                if a[key].tolist() != b[key].tolist():
                    return checked, f"{key}, episode {a['episode']}, frame {a['frame_index']}"
            for cam in mod.SPEC["cameras"]:
                key = f"observation.images.{cam['camera']}"
                if lossy:  # per frame, the mean absolute error democli's own video checks allow
                    err = (a[key] - b[key]).abs().mean(dim=(1, 2, 3)).max().item() * 255.0
                    if err > src.video_tolerance:
                        return (
                            checked,
                            f"{key}, episode {a['episode']}, frame {a['frame_index']}: video error {err:.3g}",
                        )
                elif not torch.equal(a[key], b[key]):
                    return checked, f"{key}, episode {a['episode']}, frame {a['frame_index']}"
            checked += 1
        batch = next(iter(mod.make_loader(split, batch_size=BATCH, chunk_size=CHUNK, history=HISTORY)))
        shapes = {
            "observation.state": (BATCH, HISTORY, mod.SPEC["state_dim"]),
            "action": (BATCH, CHUNK, mod.SPEC["action_dim"]),
        }
        for cam in mod.SPEC["cameras"]:
            h, w, c = cam["shape"]
            shapes[f"observation.images.{cam['camera']}"] = (BATCH, HISTORY, c, h, w)
        for key, shape in shapes.items():
            if tuple(batch[key].shape) != shape:
                return checked, f"batch {key} has shape {tuple(batch[key].shape)}, documented {shape}"
    return checked, None


def notebook(folder: Path) -> tuple[int, str | None]:
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(folder / "visualize_episodes.ipynb", as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(folder)}}).execute()
    figures = sum(
        1
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if "image/png" in out.get("data", {})
    )
    held = len(json.loads((folder / "episode_map.json").read_text(encoding="utf-8"))["episodes"])
    want = min(5, held)  # five episodes, or every episode of a folder that holds fewer
    return figures, None if figures == want else f"the notebook drew {figures} figures, not {want}"


def main(argv) -> int:
    import torch

    folder, source = Path(argv[1]), Path(argv[2])
    err = standalone(folder)
    if err:
        return fail(f"{folder}/load_dataset.py as a script: {err}")
    checked, err = compare(folder, source)
    if err:
        return fail(f"{folder}: {err}")
    figures, err = notebook(folder)
    if err:
        return fail(f"{folder}: {err}")
    print(
        f"OK package {folder} (torch {torch.__version__}): {checked} windows equal to democli's loader, "
        f"the notebook drew {figures} figures"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
