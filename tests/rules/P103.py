"""P103: stats.json's std of joint_positions doubled: training still works, the statistics are wrong."""

import probe_data
from democli.pipeline.probe import probe


def run(tmp_path):
    version = probe_data.stats_scaled(tmp_path / "double", "observations/joint_positions", 2.0)
    return probe(version, epochs=10, run=probe_data.RUN).report, [
        {"code": "P103", "key": "observations/joint_positions", "frames": None}
    ]
