"""Q202: 6 episodes against a quota of 100 per task variant: all three variants under-filled."""

from democli.pipeline import RunOptions
from democli.pipeline.filter import filter_episodes
from democli.synth import synthesize

from conftest import CONTRACT


def run(tmp_path):
    raw = tmp_path / "raw"
    synthesize(raw, episodes=6, seed=5, faults="none")
    (raw / "contract.yaml").write_text(
        CONTRACT.read_text()
        .replace("axes: [task_variant, object_id, environment_config]", "axes: [task_variant]")
        .replace("min_per_cell: 3", "min_per_cell: 100")
        .replace("min_operator_success: 0.8", "min_operator_success: 0")
        .replace("max_duration_variance: 0.2", "max_duration_variance: 10")
    )
    report = filter_episodes(raw, drop_bottom=0.0, keep_failures=True, run=RunOptions(workers=0, cache_dir=None)).report
    return report, [
        {"code": "Q202", "key": f"coverage/task_variant={v}", "frames": None, "episode": None}
        for v in ("pick_block", "pick_bottle", "pick_mug")
    ]
