"""F205's tolerance on a real sample's own per-episode statistics: float32 noise on a
near-constant dimension is not "stale", a change of the order of a dimension's spread is."""

from __future__ import annotations

import json
import shutil

import numpy as np

from conftest import shared_data
from democli.infer import infer_contract
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate

RUN = RunOptions(workers=1, cache_dir=None)
SAMPLE = "lerobot/dobot_cr5_v21"
FEATURE = "observation.state"


def _copy(tmp_path):
    folder = tmp_path / "dobot"
    shutil.copytree(shared_data(SAMPLE), folder, ignore=shutil.ignore_patterns("videos"))
    info = json.loads((folder / "meta" / "info.json").read_text())
    info["features"] = {k: v for k, v in info["features"].items() if v.get("dtype") != "video"}
    info["total_videos"] = 0
    (folder / "meta" / "info.json").write_text(json.dumps(info))
    (folder / "contract.yaml").write_text(infer_contract(folder).text)
    return folder


def _edit_stats(folder, change) -> None:
    path = folder / "meta" / "episodes_stats.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    change(rows[0]["stats"][FEATURE])
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _f205(folder) -> list[dict]:
    report = validate(folder, select=("F205",), run=RUN).report
    return [f for f in report["findings"] if f["code"] == "F205"]


def _float32_writer_stats(folder) -> dict:
    """Episode 0's statistics as a float32 writer taking sqrt(E[x²] - E[x]²) computes them."""
    import pyarrow.parquet as pq

    data = sorted((folder / "data").rglob("*.parquet"))[0]
    x = np.stack(pq.read_table(data).column(FEATURE).to_numpy(zero_copy_only=False)).astype(np.float32)
    mean = x.mean(axis=0, dtype=np.float32)
    std = np.sqrt(np.maximum((x * x).mean(axis=0, dtype=np.float32) - mean * mean, 0))
    return {"mean": mean.tolist(), "std": std.tolist(), "x": x.astype(np.float64)}


def test_float32_noise_on_a_near_constant_dimension_is_not_stale(tmp_path):
    folder = _copy(tmp_path)
    assert _f205(folder) == []  # the sample's own statistics pass as written
    written = _float32_writer_stats(folder)
    x = written.pop("x")
    # the near-constant joint (std 4.1e-4 at -1.59) comes out of such a writer at 1.5e-3
    d = int(np.argmin(x.std(axis=0)[:5]))
    assert abs(written["std"][d] - x[:, d].std()) > 1e-3

    def rewrite(s):
        s.update(written)

    _edit_stats(folder, rewrite)
    assert _f205(folder) == []


def test_a_real_change_of_the_spread_is_still_stale(tmp_path):
    folder = _copy(tmp_path)
    stats = json.loads((folder / "meta" / "episodes_stats.jsonl").read_text().splitlines()[0])["stats"][FEATURE]
    near = int(np.argmin(stats["std"][:5]))  # the near-constant joint: a tenth of its spread
    spread = stats["max"][near] - stats["min"][near]

    def stale(s):
        s["mean"][near] += 0.5 * spread
        s["std"][0] *= 1.05  # a moving joint: 5% more spread

    _edit_stats(folder, stale)
    found = _f205(folder)
    assert [(f["episode"], f["key"]) for f in found] == [("episode_000000", FEATURE)]
    assert found[0]["message"].startswith(f"declared mean/std of {FEATURE} for episode_000000 differ")
