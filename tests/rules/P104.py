"""P104: one session's delta_ee[0] offset by 0.3 (a controller bias): named by its session id."""

import probe_data
from democli.pipeline.probe import probe


def run(tmp_path):
    version, session = probe_data.action_bias(tmp_path / "bias", 0.3)
    return probe(version, run=probe_data.RUN).report, [
        {"code": "P104", "key": f"metadata/session_id={session}", "frames": None}
    ]
