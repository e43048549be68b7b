"""P101: every episode's actions replaced by another episode's: the state predicts nothing."""

import probe_data
from democli.pipeline.probe import probe


def run(tmp_path):
    version = probe_data.restat(probe_data.shuffled(tmp_path / "shuffled"))
    return probe(version, epochs=20, run=probe_data.RUN).report, [{"code": "P101", "key": None, "frames": None}]
