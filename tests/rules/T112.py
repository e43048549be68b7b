"""T112: every action recorded 3 frames late; no per-episode rule can see it."""

import probe_data
from democli.pipeline.probe import probe


def run(tmp_path):
    version = probe_data.lagged(tmp_path / "lag3", 3)
    return probe(version, epochs=10, run=probe_data.RUN).report, [{"code": "T112", "key": None, "frames": None}]
