"""T111: every episode's stamps run regularly at 9 Hz where the contract (a LeRobot info.json
fps) declares 10: one dataset-level finding beside each episode's T109."""

import h5py
import numpy as np

from democli.pipeline import RunOptions
from democli.pipeline.validate import validate
from democli.synth import synthesize


def run(tmp_path):
    raw = tmp_path / "raw"
    synthesize(raw, episodes=3, seed=3, faults="none")
    for path in sorted(raw.glob("*.h5")):
        with h5py.File(path, "r+") as f:
            ts = f["timestamps"][()]
            f["timestamps"][...] = ts[0] + np.arange(len(ts)) / 9.0
            for key in list(f.get("observation_timestamps", {})):
                f[f"observation_timestamps/{key}"][...] = f["timestamps"][()] + 0.005
    report = validate(raw, run=RunOptions(workers=1, cache_dir=None)).report
    expected = [{"code": "T111", "key": "timestamps", "frames": None, "episode": None}]
    expected += [
        {"code": "T109", "key": "timestamps", "frames": [0, f["frames"][1]], "episode": f["episode"]}
        for f in report["findings"]
        if f["code"] == "T109"
    ]
    assert len(expected) == 4
    return report, expected
