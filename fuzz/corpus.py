"""Seed corpora for the fuzz harnesses, generated at run time from democli's own synthesizer
(nothing is copied from outside the repository): ``python fuzz/corpus.py OUT``.

OUT/canonical  small canonical episode files (a synthetic episode cut to a few frames)
OUT/tfrecord   an RLDS shard written by ``democli export --to rlds`` (plus its folder)
OUT/lerobot    info.json and data parquet of ``democli export --to lerobot`` (plus its folder)
OUT/contract   the reference contract
OUT/manifest   a version's dataset.json
OUT/templates  the folders the harnesses write their input into
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

FRAMES = 8


def _cut(src: Path, dst: Path, frames: int = FRAMES) -> None:
    """Copy an episode keeping only its first ``frames`` frames (and raw samples), attributes intact."""
    import h5py

    with h5py.File(src, "r") as fin, h5py.File(dst, "w") as fout:
        for k, v in fin.attrs.items():
            fout.attrs[k] = v

        def copy(name, obj):
            if isinstance(obj, h5py.Group):
                g = fout.require_group(name)
                for k, v in obj.attrs.items():
                    g.attrs[k] = v
            elif isinstance(obj, h5py.Dataset):
                data = obj[:frames] if obj.shape else obj[()]
                d = fout.create_dataset(name, data=data, compression="gzip" if data.ndim >= 3 else None)
                for k, v in obj.attrs.items():
                    d.attrs[k] = v

        fin.visititems(copy)


def make_corpus(out: Path) -> Path:
    from typer.testing import CliRunner

    from democli.cli.app import app
    from democli.synth import synthesize

    out = Path(out)
    work = out / "work"
    synthesize(work / "synth", episodes=3, seed=1, faults="none", workers=1)
    raw = work / "raw"
    raw.mkdir()
    shutil.copy(work / "synth" / "contract.yaml", raw)
    for p in sorted((work / "synth").glob("*.h5")):
        _cut(p, raw / p.name)
    runner = CliRunner()

    def cli(*args):
        r = runner.invoke(app, [str(a) for a in args])
        if r.exit_code != 0:
            raise RuntimeError(f"democli {' '.join(map(str, args))}: {r.output}")

    cli("validate", raw, "-o", work / "v1", "-j", "0", "--no-cache")
    cli("export", work / "v1", "--to", "rlds", "-o", work / "rlds", "-j", "0")
    cli("export", work / "v1", "--to", "lerobot", "-o", work / "lerobot", "-j", "0")

    for name in ("canonical", "tfrecord", "lerobot", "contract", "manifest", "templates"):
        (out / name).mkdir(parents=True, exist_ok=True)
    for p in sorted(raw.glob("*.h5")):
        shutil.copy(p, out / "canonical" / p.name)
    rlds = next(p.parent.parent for p in (work / "rlds").rglob("dataset_info.json"))
    shutil.copytree(rlds, out / "templates" / "rlds")
    for p in sorted((out / "templates" / "rlds").rglob("*.tfrecord-*")):
        shutil.copy(p, out / "tfrecord" / p.name)
    shutil.copytree(work / "lerobot", out / "templates" / "lerobot")
    shutil.copy(work / "lerobot" / "meta" / "info.json", out / "lerobot" / "info.json")
    for i, p in enumerate(sorted((work / "lerobot" / "data").rglob("*.parquet"))):
        shutil.copy(p, out / "lerobot" / f"data-{i}.parquet")
    _hostile_seeds(out, work)
    shutil.copy(raw / "contract.yaml", out / "contract" / "contract.yaml")
    shutil.copy(raw / "contract.yaml", out / "templates" / "contract.yaml")
    shutil.copy(work / "v1" / "dataset.json", out / "manifest" / "dataset.json")
    shutil.copytree(work / "v1", out / "templates" / "version", symlinks=True)
    shutil.rmtree(work)
    return out


def _hostile_seeds(out: Path, work: Path) -> None:
    """Seeds of the attack classes docs/security.md lists, so the fuzzer starts from them:
    info.json with an allocating template width, a foreign field, an escaping video key, fps
    that is no rate, deep nesting; a manifest whose episode id leads out of the version."""
    import json

    info = json.loads((work / "lerobot" / "meta" / "info.json").read_text())
    video = next((k for k, v in info.get("features", {}).items() if v.get("dtype") == "video"), None)
    variants = {
        "wide-template": {**info, "data_path": "data/{file_index:>300000000}.parquet"},
        "foreign-field": {**info, "data_path": "data/{episode_index.__class__}.parquet"},
        "escaping-path": {**info, "data_path": "../../{episode_index}.parquet"},
        "fps-zero": {**info, "fps": 0},
        "fps-negative": {**info, "fps": -30},
    }
    if video is not None:
        features = dict(info["features"])
        features["../../x"] = features.pop(video)
        variants["escaping-video-key"] = {**info, "features": features}
    for name, doc in variants.items():
        (out / "lerobot" / f"info-{name}.json").write_text(json.dumps(doc))
    (out / "lerobot" / "info-fps-nan.json").write_text(json.dumps({**info, "fps": float("nan")}))
    (out / "lerobot" / "info-nested.json").write_text("{" + '"a":[' * 50_000 + "]" * 50_000 + "}")
    # planting programs (fuzz/common.py plant_program): each kind at a few entries, metadata included
    from common import PLANT_MARK, PLANTS

    for kind in range(len(PLANTS)):
        for entry in (0, 3, 7):
            for harness in ("lerobot", "tfrecord"):
                (out / harness / f"plant-{entry}-{kind}.bin").write_bytes(PLANT_MARK + bytes([entry, kind]))
    manifest = json.loads((work / "v1" / "dataset.json").read_text())
    if manifest.get("episodes"):
        manifest["episodes"][0]["id"] = "../raw/episode_000000"
        (out / "manifest" / "dataset-escaping-id.json").write_text(json.dumps(manifest))


if __name__ == "__main__":
    print(make_corpus(Path(sys.argv[1])))
