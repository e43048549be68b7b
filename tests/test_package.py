"""What ships beside every export: load_dataset.py, visualize_episodes.ipynb and the complete card.

A synthetic chain with known faults (validate, clean, split, normalize) is exported to every
format; the package files are checked for what they import, what they know of the contract and
their bytes; load_dataset.py runs in a subprocess wherever torch is importable (this
interpreter, or the one ``DEMOCLI_TORCH_PYTHON`` names) and its normalised values are compared
with stats.json applied by hand; the card is checked field by field against the guide's list.
`make test-interop` (interop/check_package.py) compares every window with democli's loader and
executes the notebook.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import CONTRACT, shared_data

from democli.errors import InputError, UsageError
from democli.exporters import EpisodeInfo, card, package
from democli.pipeline import RunOptions
from democli.pipeline.export import export

RUN = RunOptions(workers=2, cache_dir=None)
FORMATS = ("lerobot", "rlds", "robomimic", "act", "diffusion-policy")
# What load_dataset.py may import: the standard library, numpy, torch and the formats' readers.
ALLOWED = {"__future__", "argparse", "json", "io", "pathlib", "numpy", "torch", "PIL", "pyarrow", "h5py", "zarr", "av"}
# The dataset-card guide's list, in its words, and the card section that holds each.
GUIDE = {
    "robot platform and end-effector": "## Robot platform and end effector",
    "camera models and calibration parameters": "## Cameras: models and calibration",
    "teleoperation interface": "## Teleoperation interface",
    "action space definition with units and coordinate frame": "## Action space",
    "total episodes and hours of data": "## Episodes and hours",
    "per-task episode counts": "## Episodes per task",
    "operator count and demographics": "## Operators",
    "collection date range": "## Collection date range",
    "known biases and limitations": "## Known biases and limitations",
    "license terms": "## Licence",
    "the observation-action contract": "## Observation–action contract",
    "the normalisation statistics": "## Normalisation statistics",
}


@pytest.fixture(scope="module")
def chain(tmp_path_factory) -> dict:
    """raw (NaN and out-of-range faults) -> validate -> clean -> split -> normalize, exported to every format."""
    from democli.pipeline.clean import clean
    from democli.pipeline.normalize import normalize
    from democli.pipeline.split import split
    from democli.pipeline.validate import validate
    from democli.synth import synthesize

    base = tmp_path_factory.mktemp("package")
    synthesize(base / "raw", episodes=12, seed=4, faults="nan=0.15,out_of_range=0.1", workers=2)
    validate(base / "raw", out=base / "v1", run=RUN)
    clean(base / "v1", out=base / "v2", run=RUN)
    split(base / "v2", out=base / "v3", run=RUN)
    normalize(base / "v3", out=base / "v4", run=RUN)
    outs = {}
    for fmt in FORMATS:
        outs[fmt] = base / f"x-{fmt}"
        export(base / "v4", to=fmt, out=outs[fmt], run=RUN)
    return {
        "base": base,
        "version": base / "v4",
        "outs": outs,
        "faults": json.loads((base / "raw" / "faults.json").read_text())["faults"],
    }


def _imports(source: str) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            names.add((node.module or "").split(".")[0])
    return names


def _spec(folder: Path) -> dict:
    tree = ast.parse((folder / package.LOADER).read_text())
    for node in tree.body:
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", None) == "SPEC":
            return ast.literal_eval(node.value)
    raise AssertionError("no SPEC in load_dataset.py")


def test_every_export_ships_a_standalone_loader_and_notebook(chain):
    for fmt, out in chain["outs"].items():
        text = (out / package.LOADER).read_text()
        assert _imports(text) <= ALLOWED, (fmt, _imports(text) - ALLOWED)
        assert "democli" not in _imports(text)
        spec = _spec(out)
        assert spec["format"] == fmt
        # From the contract's export block: state = joint_positions (7) + ee_pose (7), action 6 + 1.
        assert [(p["key"], p["start"], p["stop"]) for p in spec["state"]] == [
            ("joint_positions", 0, 7),
            ("ee_pose", 7, 14),
        ]
        assert [(p["key"], p["start"], p["stop"]) for p in spec["action"]] == [("delta_ee", 0, 6), ("gripper", 6, 7)]
        assert [c["camera"] for c in spec["cameras"]] == ["wrist", "external"]
        assert spec["end_effector"] == {
            "key": "observations/ee_pose",
            "start": 7,
            "stop": 10,
            "units": "m",
            "frame": "base",
        }
        nb = json.loads((out / package.NOTEBOOK).read_text())
        assert nb["nbformat"] == 4 and [c["cell_type"] for c in nb["cells"]] == ["markdown", "code", "code", "code"]
        code = "\n".join("".join(c["source"]) for c in nb["cells"][1:])
        assert "from load_dataset import" in code and "democli" not in code
        ast.parse(code.replace("%matplotlib inline", ""))
        assert "## How to load" in (out / "README.md").read_text()
        assert f"python {package.LOADER} --split train" in (out / "README.md").read_text()


def test_package_bytes_are_deterministic(chain, tmp_path):
    again = tmp_path / "again"
    export(chain["version"], to="act", out=again, run=RunOptions(workers=1, cache_dir=None))
    for name in (*package.FILES, "README.md"):
        assert (again / name).read_bytes() == (chain["outs"]["act"] / name).read_bytes(), name
    # One template for every format: the files differ only in SPEC.
    a, b = ((chain["outs"][f] / package.LOADER).read_text() for f in ("act", "rlds"))
    strip = lambda t: t[: t.index("SPEC: dict = ")] + t[t.index("\nROOT = ") :]  # noqa: E731
    assert strip(a) == strip(b) and a != b


def _torch_python() -> str:
    if importlib.util.find_spec("torch") is not None:
        return sys.executable
    other = os.environ.get("DEMOCLI_TORCH_PYTHON")
    if other and subprocess.run([other, "-c", "import torch"], capture_output=True).returncode == 0:
        return other
    pytest.skip(
        "torch is not importable here (set DEMOCLI_TORCH_PYTHON to a Python with torch 2.13.0, "
        "h5py, pyarrow, pillow and zarr<3; make test-interop runs these scripts in such a venv)"
    )


PROBE = """
import json, sys
sys.path.insert(0, ".")
from load_dataset import EpisodeDataset, make_loader
ds = EpisodeDataset(split="val", chunk_size=4, history=2)
item = ds[0]
batch = next(iter(make_loader("train", batch_size=3, chunk_size=4, history=2)))
print(json.dumps({"episode": item["episode"], "state": item["observation.state"].tolist(),
                  "action": item["action"].tolist(), "obs_pad": item["observation_pad"].tolist(),
                  "shapes": {k: list(v.shape) for k, v in batch.items() if hasattr(v, "shape")}}))
"""


@pytest.mark.parametrize("fmt", FORMATS)
def test_load_dataset_runs_and_normalises_with_the_train_statistics(chain, fmt):
    python = _torch_python()
    out = chain["outs"][fmt]
    r = subprocess.run(
        [python, "-c", PROBE], cwd=out, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": ""}
    )
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["shapes"]["observation.state"] == [3, 2, 14] and got["shapes"]["action"] == [3, 4, 7]
    assert got["shapes"]["observation.images.wrist"] == [3, 2, 3, 96, 96]
    assert got["obs_pad"] == [True, False]
    # The truth: the first val episode's frame 0, read with democli, normalised by stats.json by hand.
    from democli.exporters.check import SourceEpisodes

    src = SourceEpisodes(chain["version"])
    splits = json.loads((chain["version"] / "splits.json").read_text())["episodes"]
    first_val = sorted(i for i, s in splits.items() if s == "val")[0]
    assert got["episode"] == first_val
    fr = src.frames(first_val)
    stats = json.loads((chain["version"] / "stats.json").read_text())["features"]
    jp, ee, de = (stats[k] for k in ("observations/joint_positions", "observations/ee_pose", "actions/delta_ee"))
    want_state = np.concatenate(
        [
            (fr.state[0, :7] - np.float32(jp["mean"])) / np.float32(jp["std"]),
            (fr.state[0, 7:] - np.float32(ee["mean"])) / np.float32(ee["std"]),
        ]
    )
    np.testing.assert_allclose(got["state"][1], want_state, atol=1e-5)
    np.testing.assert_allclose(got["state"][0], want_state, atol=1e-5)  # padded: frame 0 repeated
    want_action = (fr.action[:4, :6] - np.float32(de["mean"])) / np.float32(de["std"])
    np.testing.assert_allclose(np.asarray(got["action"])[:, :6], want_action, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(got["action"])[:, 6], fr.action[:4, 6])  # gripper: policy none


def test_card_has_every_field_of_the_guide(chain):
    text = (chain["outs"]["lerobot"] / "README.md").read_text()
    heads = [line for line in text.splitlines() if line.startswith("## ")]
    for field, head in GUIDE.items():
        assert head in heads, f"the card lacks {field!r} ({head})"
    # In the guide's order.
    assert [h for h in heads if h in GUIDE.values()] == list(GUIDE.values())
    contract = yaml.safe_load(CONTRACT.read_text())
    assert f"| platform | {contract['robot']['platform']} |" in text
    assert (
        "| wrist | 96x96x3 | RealSense D405 | unknown — fill in `cameras.wrist.intrinsics` | unknown — fill in "
        "`cameras.wrist.extrinsics` |" in text
    )
    assert contract["card"]["teleoperation"] in text and contract["card"]["license"] in text
    assert "| 0:6 | delta_ee | normalized | ee | continuous | delta | [-1, 1] |" in text
    assert "Demographics: unknown — fill in `card.operator_demographics`" in text
    assert "- unknown — fill in `card.known_biases`" in text
    for line in contract["card"]["known_limitations"]:
        assert f"- {line}" in text


def test_card_counts_are_the_data(chain):
    from democli.exporters.check import SourceEpisodes

    version = chain["version"]
    src = SourceEpisodes(version)
    ids = [r.id for r in src.input.refs]
    meta = {i: src.metadata(i) for i in ids}
    frames = sum(src.frames(i).frames for i in ids)
    text = (chain["outs"]["rlds"] / "README.md").read_text()
    assert f"{len(ids)} episodes, {frames} frames, {frames / 10 / 3600:.3f} hours of data" in text
    for task, n in Counter(m["task_variant"] for m in meta.values()).items():
        assert f"| {task} | {n} |" in text
    ops = Counter(m["operator_id"] for m in meta.values())
    assert f"{len(ops)} operators (from the episodes' operator_id)." in text
    for op, n in ops.items():
        assert f"| {op} | {n} |" in text
    # What clean removed is what was injected: one row per stage, the codes counted.
    injected = Counter(f["code"] for f in chain["faults"])
    assert sum(injected.values()) > 0
    why = ", ".join(f"{code} x{n}" for code, n in sorted(injected.items()))
    assert f"| clean | {sum(injected.values())} | {why} |" in text
    assert "| validate | 0 | - |" in text and "| normalize | 0 | - |" in text
    std = json.loads((chain["outs"]["rlds"] / "export_stats.json").read_text())["action"]["std"]
    assert "| action | delta_ee.0 | mean_std | " in text and f"| {std[0]:.4g} |" in text


def test_metadata_and_card_block_are_escaped(tmp_path):
    """Hostile metadata and card fields render as text: no raw tag reaches the Markdown."""
    import h5py

    from democli.synth import synthesize

    raw = tmp_path / "raw"
    synthesize(raw, episodes=3, seed=1, faults="none", workers=1)
    first = sorted(raw.glob("*.h5"))[0]
    with h5py.File(first, "r+") as f:
        meta = json.loads(f.attrs["metadata"])
        meta["operator_id"] = "<script>alert(1)</script>"
        meta["task_variant"] = "<img src=x onerror=alert(1)>|[x](javascript:alert(1))"
        f.attrs["metadata"] = json.dumps(meta)
    doc = yaml.safe_load(CONTRACT.read_text())
    doc["card"] = {
        "license": "<img src=x onerror=alert(2)>",
        "known_biases": ["**all** <b>day</b>"],
        "operator_demographics": "# heading\n- list",
    }
    contract = tmp_path / "hostile.yaml"
    contract.write_text(yaml.safe_dump(doc))
    export(raw, to="act", out=tmp_path / "x", contract=contract, run=RUN)
    text = (tmp_path / "x" / "README.md").read_text()
    for raw_html in ("<script", "<img", "<b>", "[x](", "**all**"):
        assert raw_html not in text, raw_html
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    assert "\\[x\\](javascript:alert(1))" in text and "\\*\\*all\\*\\*" in text
    assert "Demographics: \\# heading - list" in text


def test_dates_from_session_ids_and_unknown_without():
    def info(session, start=0.0):
        return EpisodeInfo("e", "train", 10, "t", start, {"session_id": session}, {})

    assert card.date_range([info("op1-2024-03-05-a"), info("20240310_op2"), info("op3")]) == (
        "2024-03-05 to 2024-03-10",
        "from the dates in the session ids",
    )
    assert card.date_range([info("op1-s01"), info("op2-s02")]) is None
    assert card.date_range([info("x", 1.7e9), info("y", 1.7e9 + 86400 * 3)])[0] == "2023-11-14 to 2023-11-17"


def test_card_only_regenerates_the_card_and_package(chain, tmp_path):
    out = tmp_path / "act"
    shutil.copytree(chain["outs"]["act"], out)
    for name in (*package.FILES, "README.md"):
        (out / name).write_text("stale")
    data_before = (out / "train" / "episode_0.hdf5").read_bytes()
    export(chain["version"], to="act", out=out, card_only=True, run=RUN)
    for name in (*package.FILES, "README.md"):
        assert (out / name).read_bytes() == (chain["outs"]["act"] / name).read_bytes(), name
    assert (out / "train" / "episode_0.hdf5").read_bytes() == data_before
    # What the format could not carry, and who loaded it, come from reports/export.json when it has them.
    report = json.loads((out / "reports" / "export.json").read_text())
    report["not_carried"] = [{"field": "metadata.<b>object_id</b>", "reason": "ACT has no metadata slot"}]
    report["verified"] = {"consumer": "act-loader", "version": "1.2", "checks": ["qpos", "action"]}
    (out / "reports" / "export.json").write_text(json.dumps(report))
    export(chain["version"], to="act", out=out, card_only=True, run=RUN)
    text = (out / "README.md").read_text()
    assert "- Not carried into this format: metadata.&lt;b&gt;object_id&lt;/b&gt; (ACT has no metadata slot)." in text
    assert "## Verified\n\nLoaded by act-loader 1.2: qpos, action." in text
    with pytest.raises(UsageError, match="export to act, not rlds"):
        export(chain["version"], to="rlds", out=out, card_only=True, run=RUN)
    with pytest.raises(InputError, match="exported from another version"):
        export(chain["base"] / "v3", to="act", out=out, card_only=True, run=RUN)
    with pytest.raises(InputError, match="not a democli export"):
        export(chain["version"], to="act", out=tmp_path / "none", card_only=True, run=RUN)


def test_card_only_from_the_cli(chain, tmp_path):
    from typer.testing import CliRunner

    from democli.cli.app import app

    out = tmp_path / "dp"
    shutil.copytree(chain["outs"]["diffusion-policy"], out)
    (out / "README.md").unlink()
    r = CliRunner().invoke(
        app,
        ["export", str(chain["version"]), "--to", "diffusion-policy", "-o", str(out), "--card-only", "--workers", "2"],
    )
    assert r.exit_code == 0, r.output
    assert "wrote the card, load_dataset.py and visualize_episodes.ipynb of" in r.output
    assert (out / "README.md").read_bytes() == (chain["outs"]["diffusion-policy"] / "README.md").read_bytes()
    r = CliRunner().invoke(
        app,
        ["export", str(chain["version"]), "--to", "diffusion-policy", "-o", str(tmp_path / "missing"), "--card-only"],
    )
    assert r.exit_code == 2 and "not a democli export" in r.output and "Traceback" not in r.output


def test_real_rlds_sample_card_and_loader(tmp_path):
    """BridgeData (RLDS, 4 JPEG cameras, no robot or camera facts in its inferred contract)."""
    from democli.contract import load_contract
    from democli.exporters.vectors import layout_of, read_frames
    from democli.formats import open_episode, open_input
    from democli.infer import infer_contract

    data = shared_data("rlds/bridge_debug")
    contract = tmp_path / "bridge.yaml"
    contract.write_text(infer_contract(data).text)
    out = tmp_path / "act"
    export(data, to="act", out=out, contract=contract, run=RUN)
    text = (out / "README.md").read_text()
    heads = [line for line in text.splitlines() if line.startswith("## ")]
    assert all(h in heads for h in GUIDE.values())
    assert "| platform | unknown — fill in `robot.platform` |" in text  # infer's placeholder is not a fact
    for cam in ("image_0", "image_1", "image_2", "image_3"):
        assert f"| {cam} | 64x64x3 | unknown — fill in `cameras.{cam}.model` |" in text
    c = load_contract(contract)
    inp = open_input(data)
    tasks = Counter()
    for ref in inp.refs:
        with open_episode(inp.root, ref, c) as ep:
            tasks[read_frames(ep, layout_of(c)).task] += 1
    assert f"{sum(tasks.values())} episodes" in text
    for task, n in tasks.items():
        assert f"| {card.md(task)} | {n} |" in text
    spec = _spec(out)
    assert spec["state_dim"] == 7 and spec["action_dim"] == 7 and spec["end_effector"] is None
    assert [x["camera"] for x in spec["cameras"]] == ["image_0", "image_1", "image_2", "image_3"]
    python = _torch_python()
    r = subprocess.run(
        [python, package.LOADER, "--batch-size", "2", "--chunk-size", "3"],
        cwd=out,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": ""},
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "observation.state: (2, 2, 7) float32" in r.stdout and "action: (2, 3, 7) float32" in r.stdout
    assert "observation.images.image_3: (2, 2, 3, 64, 64) float32" in r.stdout
