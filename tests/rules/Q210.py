"""Q210: four episodes against ratios 0.8 / 0.1 / 0.1: test is left empty, with a warning."""

from democli.pipeline import RunOptions
from democli.pipeline.split import split
from democli.synth import synthesize


def run(tmp_path):
    raw = tmp_path / "raw"
    synthesize(raw, episodes=4, seed=2, faults="none")
    report = split(raw, run=RunOptions(workers=0, cache_dir=None)).report
    return report, [{"code": "Q210", "key": "splits/test", "frames": None, "episode": None}]
