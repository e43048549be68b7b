"""What ships beside every export's data so a training team can use it as it is:
``load_dataset.py`` (a PyTorch Dataset and ``make_loader()``) and ``visualize_episodes.ipynb``
(five random episodes: RGB frames, end-effector trajectories, action profiles).

Both are generated from the export's contract (its vectors, cameras and end-effector position)
and import nothing of democli: ``load_dataset.py`` is ``load_dataset_template.py`` with its
``SPEC`` filled in, the notebook reads the export through it. Their bytes depend only on the
contract, the format and the export options.
"""

from __future__ import annotations

import json
import pprint
from pathlib import Path
from typing import Any

LOADER = "load_dataset.py"
NOTEBOOK = "visualize_episodes.ipynb"
FILES = (LOADER, NOTEBOOK)
TEMPLATE = Path(__file__).with_name("load_dataset_template.py")
SPEC_LINE = "SPEC: dict = {}  # written by the exporter\n"
NOTEBOOK_SEED = 0
NOTEBOOK_EPISODES = 5

# What each format's load_dataset.py reads with (the card names it).
READERS = {
    "lerobot": "pyarrow (parquet), Pillow (PNG frames) or PyAV (a --video export)",
    "rlds": "a TFRecord reader inside the script (no TensorFlow) and Pillow (PNG frames)",
    "robomimic": "h5py",
    "act": "h5py",
    "diffusion-policy": "zarr 2",
}


def end_effector(contract, layout) -> dict[str, Any] | None:
    """The state slice of the contract's first ``quality.position`` (metres), or None."""
    for ref in getattr(contract, "positions", ()) or ():
        for part in layout.state:
            if part.path.split("/", 1)[1] == ref.key:
                return {
                    "key": part.path,
                    "start": part.start + ref.start,
                    "stop": part.start + ref.stop,
                    "units": "m",
                    "frame": part.frame,
                }
    return None


def spec_of(job, exporter_name: str) -> dict[str, Any]:
    """Everything load_dataset.py needs to know about this export (plain JSON-able values)."""
    from democli.exporters.rlds import snake, version_of

    lay, c = job.layout, job.contract

    def parts(ps):
        return [
            {
                "path": p.path,
                "key": p.path.split("/", 1)[1],
                "start": p.start,
                "stop": p.stop,
                "units": p.units,
                "frame": p.frame,
            }
            for p in ps
        ]

    return {
        "format": exporter_name,
        "contract": {"name": c.name, "version": c.version},
        "hz": lay.hz,
        "chunk": job.chunk,
        "history": job.history,
        "state": parts(lay.state),
        "action": parts(lay.action),
        "state_dim": lay.state_dim,
        "action_dim": lay.action_dim,
        "state_names": lay.state_names,
        "action_names": lay.action_names,
        "cameras": [{"camera": cam, "key": path, "shape": list(lay.image_shapes[cam])} for path, cam in lay.images],
        "end_effector": end_effector(c, lay),
        "rlds_dir": f"{snake(job.name)}/{version_of(job)}" if exporter_name == "rlds" else None,
    }


def loader_text(spec: dict[str, Any]) -> str:
    template = TEMPLATE.read_text(encoding="utf-8")
    if template.count(SPEC_LINE) != 1:
        raise RuntimeError(f"{TEMPLATE.name} must hold the line {SPEC_LINE.strip()!r} once")
    literal = pprint.pformat(spec, indent=1, width=110, sort_dicts=True)
    return template.replace(SPEC_LINE, f"SPEC: dict = {literal}\n")


INTRO = """# Five random episodes

RGB frames, the end-effector trajectory and the action profiles of five episodes drawn at
random (seed {seed}) from this export, read with `load_dataset.py` beside this notebook (run it
from this folder; it needs torch, numpy, matplotlib and the reader `load_dataset.py` names)."""

SETUP = """%matplotlib inline
import random

import matplotlib.pyplot as plt
import numpy as np

from load_dataset import SPEC, EpisodeDataset

ds = EpisodeDataset(split=None, normalize=False)
picks = sorted(random.Random({seed}).sample(range(len(ds.episodes)), min({n}, len(ds.episodes))))
print(f"{{len(ds.episodes)}} episodes; showing", [ds.episodes[e][0] for e in picks])"""

DRAW = """FRAMES = 4  # frames shown per camera, evenly spaced
EE = SPEC["end_effector"]


def show(e):
    ep = ds.episode(e, normalize=False)
    cams, n = list(ep["images"]), len(ep["action"])
    seconds = np.arange(n) / SPEC["hz"]
    fig = plt.figure(figsize=(14, 2.8 * (len(cams) + 1.4)))
    grid = fig.add_gridspec(len(cams) + 1, FRAMES, height_ratios=[1] * len(cams) + [1.4])
    for r, cam in enumerate(cams):
        for c, t in enumerate(np.linspace(0, n - 1, FRAMES).round().astype(int)):
            ax = fig.add_subplot(grid[r, c])
            ax.imshow(ep["images"][cam][t])
            ax.set_title(f"{cam}, t = {t / SPEC['hz']:.1f} s", fontsize=9)
            ax.axis("off")
    ax = fig.add_subplot(grid[-1, : FRAMES // 2])
    if EE:
        p = ep["state"][:, EE["start"]:EE["stop"]]
        for i, j, label in ((0, 1, "x-y"), (0, 2, "x-z")):
            if p.shape[1] > j:
                ax.plot(p[:, i], p[:, j], label=label)
                ax.scatter(p[[0, -1], i], p[[0, -1], j], c=["green", "red"], s=20, zorder=3)
        ax.set_xlabel(f"x ({EE['units']}, frame {EE['frame'] or 'unstated'})")
        ax.set_title("end-effector trajectory (green start, red end)", fontsize=9)
        ax.legend(fontsize=7)
        ax.set_aspect("equal", adjustable="datalim")
    else:
        ax.text(0.5, 0.5, "no end-effector position in the contract (quality.position)", ha="center")
        ax.axis("off")
    ax = fig.add_subplot(grid[-1, FRAMES // 2:])
    for d, name in enumerate(SPEC["action_names"]):
        ax.plot(seconds, ep["action"][:, d], label=name, lw=1)
    ax.set_xlabel("s")
    ax.set_title("actions", fontsize=9)
    ax.legend(fontsize=6, ncol=2)
    fig.suptitle(f"{ep['id']}: {n} frames, {n / SPEC['hz']:.1f} s")
    fig.tight_layout()
    plt.show()"""

SHOW = """for e in picks:
    show(e)"""


def _cell(i: int, kind: str, text: str) -> dict[str, Any]:
    cell: dict[str, Any] = {
        "cell_type": kind,
        "id": f"cell-{i}",
        "metadata": {},
        "source": text.splitlines(keepends=True),
    }
    if kind == "code":
        cell.update({"execution_count": None, "outputs": []})
    return cell


def notebook_text() -> str:
    cells = [
        ("markdown", INTRO.format(seed=NOTEBOOK_SEED)),
        ("code", SETUP.format(seed=NOTEBOOK_SEED, n=NOTEBOOK_EPISODES)),
        ("code", DRAW),
        ("code", SHOW),
    ]
    nb = {
        "cells": [_cell(i, kind, text) for i, (kind, text) in enumerate(cells)],
        "metadata": {
            "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
            "language_info": {"name": "python"},
        },
        "nbformat": 4,
        "nbformat_minor": 5,
    }
    return json.dumps(nb, indent=1, sort_keys=True, ensure_ascii=True) + "\n"


def files(job, exporter_name: str) -> dict[str, str]:
    """The package's files by name, as text."""
    return {LOADER: loader_text(spec_of(job, exporter_name)), NOTEBOOK: notebook_text()}
