"""P102: stats.json's std of ee_pose 10^5 times too small (other units): training diverges, and
the statistics are unlike the train split's (P103)."""

import probe_data
from democli.pipeline.probe import probe


def run(tmp_path):
    version = probe_data.stats_scaled(tmp_path / "tiny", "observations/ee_pose", 1e-5)
    return probe(version, epochs=10, run=probe_data.RUN).report, [
        {"code": "P102", "key": None, "frames": None},
        {"code": "P103", "key": "observations/ee_pose", "frames": None},
    ]
