"""merge: two versions, the second with a renamed camera mapped back, equal a single-version run on the
union (the normalize statistics byte for byte); duplicates across sources are Q304; a differing rate
or field is refused naming both values, with nothing written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import pytest

from democli.errors import UsageError
from democli.formats.writer import write_episode
from democli.pipeline import RunOptions
from democli.pipeline.merge import merge
from democli.pipeline.normalize import normalize
from democli.pipeline.split import split
from democli.pipeline.validate import validate
from democli.synth import synthesize

RUN = RunOptions(workers=0, cache_dir=None)


def _renamed(src: Path, dst: Path) -> None:
    """src's episodes and contract with camera external (key image_external) called front (image_front)."""
    dst.mkdir()
    (dst / "contract.yaml").write_text((src / "contract.yaml").read_text().replace("external", "front"))
    for path in sorted(src.glob("*.h5")):
        with h5py.File(path, "r") as f:
            obs = {
                ("image_front" if k == "image_external" else k): f[f"observations/{k}"][()] for k in f["observations"]
            }
            caps = {
                ("image_front" if k == "image_external" else k): f[f"observation_timestamps/{k}"][()]
                for k in f.get("observation_timestamps", {})
            }
            raw = {k: (f[f"raw/{k}/data"][()], f[f"raw/{k}/timestamps"][()]) for k in f.get("raw", {})}
            write_episode(
                dst / path.name,
                timestamps=f["timestamps"][()],
                observations=obs,
                actions={k: f[f"actions/{k}"][()] for k in f["actions"]},
                metadata=f.attrs["metadata"],
                observation_timestamps=caps or None,
                raw=raw or None,
            )


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("merge")
    synthesize(root / "a-raw", episodes=4, seed=1, faults="none")
    synthesize(root / "b-orig", episodes=4, seed=2, faults="none")
    _renamed(root / "b-orig", root / "b-raw")
    (root / "b.yaml").write_text("keys: {image_front: image_external}\ncameras: {front: external}\n")
    union = root / "union-raw"
    union.mkdir()
    shutil.copy(root / "a-raw" / "contract.yaml", union / "contract.yaml")
    for prefix, folder in (("a", "a-raw"), ("b", "b-orig")):
        for path in sorted((root / folder).glob("*.h5")):
            shutil.copy(path, union / f"{prefix}__{path.name}")
    for name in ("a", "b", "union"):
        validate(root / f"{name}-raw", out=root / name, run=RUN)
    return root


def _stats_after_split(version: Path, work: Path) -> bytes:
    split(version, out=work / "split", run=RUN)
    normalize(work / "split", out=work / "norm", run=RUN)
    return (work / "norm" / "stats.json").read_bytes()


def test_merge_with_a_renamed_camera_equals_the_union(sources, tmp_path):
    root = sources
    before = {p: p.read_bytes() for p in (root / "b").rglob("*") if p.is_file()}
    result = merge([root / "a", root / "b"], out=tmp_path / "m", names="a,b", maps=(f"b={root / 'b.yaml'}",), run=RUN)
    assert {p: p.read_bytes() for p in (root / "b").rglob("*") if p.is_file()} == before
    merged = json.loads((tmp_path / "m" / "dataset.json").read_text())
    union = json.loads((root / "union" / "dataset.json").read_text())
    assert [e["id"] for e in merged["episodes"]] == [e["id"] for e in union["episodes"]]
    assert [e["id"] for e in merged["episodes"]][:2] == ["a__episode_000000", "a__episode_000001"]
    assert merged["contract"] == union["contract"]
    assert result.report["merge"]["duplicates"] == 0
    with h5py.File(tmp_path / "m" / "episodes" / "b__episode_000000.h5", "r") as f:
        assert sorted(f["observations"]) == ["ee_pose", "image_external", "image_wrist", "joint_positions"]
    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    stats = _stats_after_split(tmp_path / "m", tmp_path / "x")
    assert stats == _stats_after_split(root / "union", tmp_path / "y")
    assert "image_external" not in json.loads(stats).get("keys", {}) and len(stats) > 500


def test_without_the_map_the_difference_is_refused_naming_both(sources, tmp_path):
    root = sources
    with pytest.raises(UsageError, match=r"observations\.image_external: a has .*, b has \"\(absent\)\"") as err:
        merge([root / "a", root / "b"], out=tmp_path / "m", names="a,b", run=RUN)
    assert "nothing was written" in str(err.value)
    assert not (tmp_path / "m").exists()


def test_a_different_rate_is_refused(sources, tmp_path):
    root = sources
    fast = tmp_path / "fast-raw"
    shutil.copytree(root / "a-raw", fast)
    (fast / "contract.yaml").write_text(
        (fast / "contract.yaml").read_text().replace("control_hz: 10", "control_hz: 20")
    )
    validate(fast, out=tmp_path / "fast", run=RUN)
    with pytest.raises(UsageError, match=r"control_hz: a has 10, fast has 20"):
        merge([root / "a", tmp_path / "fast"], out=tmp_path / "m", names="a,fast", run=RUN)
    assert not (tmp_path / "m").exists()


def test_duplicates_across_sources_are_q304_and_dropped_when_asked(sources, tmp_path):
    root = sources
    report = merge([root / "a", root / "a"], names="a,again", run=RUN).report
    assert sorted(f["episode"] for f in report["findings"] if f["code"] == "Q304") == [
        f"again__episode_00000{i}" for i in range(4)
    ]
    result = merge([root / "a", root / "a"], out=tmp_path / "m", names="a,again", drop_duplicates=True, run=RUN)
    manifest = json.loads((tmp_path / "m" / "dataset.json").read_text())
    assert [e["id"] for e in manifest["episodes"]] == [f"a__episode_00000{i}" for i in range(4)]
    removed = json.loads((tmp_path / "m" / "removed.json").read_text())["removed"]
    assert [(r["episode"], r["reason"], r["kept"]) for r in removed] == [
        (f"again__episode_00000{i}", "duplicate", f"a__episode_00000{i}") for i in range(4)
    ]
    assert result.episodes == 4
    # the report's episodes block is the runner's, as in every stage: 8 in, 4 kept, 4 removed as duplicates
    episodes = json.loads((tmp_path / "m" / "reports" / "merge.json").read_text())["episodes"]
    assert (episodes["checked"], episodes["kept"], episodes["removed"]) == (8, 4, {"duplicate": 4})
    assert result.report["episodes"] == episodes


def test_an_episode_whose_actions_cannot_be_compared_is_merged_not_compared(tmp_path):
    """An episode with a NaN action (V101 in its version) has no exact hash: merge keeps it and
    compares the others (it raised KeyError: 'hash' before)."""
    synthesize(tmp_path / "a-raw", episodes=3, seed=1, faults="nan=1.0")
    synthesize(tmp_path / "b-raw", episodes=2, seed=2, faults="none")
    for name in ("a", "b"):
        validate(tmp_path / f"{name}-raw", out=tmp_path / name, run=RUN)
    result = merge([tmp_path / "a", tmp_path / "a", tmp_path / "b"], out=tmp_path / "m", names="a,again,b", run=RUN)
    manifest = json.loads((tmp_path / "m" / "dataset.json").read_text())
    assert len(manifest["episodes"]) == 8 and result.episodes == 8
    # the NaN episodes of a and again are not duplicates of each other by hash: nothing to compare
    findings = json.loads((tmp_path / "a" / "reports" / "validate.json").read_text())["findings"]
    nan_ids = {f["episode"] for f in findings if f["code"] == "V101"}
    assert nan_ids  # the fault is there
    q304 = {f["episode"] for f in result.report["findings"] if f["code"] == "Q304"}
    assert q304 == {f"again__{e}" for e in manifest_ids(tmp_path / "a")} - {f"again__{i}" for i in nan_ids}


def manifest_ids(version: Path) -> list[str]:
    return [e["id"] for e in json.loads((version / "dataset.json").read_text())["episodes"]]
