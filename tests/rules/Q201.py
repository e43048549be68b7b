"""Q201: one operator recorded every episode and succeeded in 6 of 10."""

from democli.formats.writer import write_episode
from democli.pipeline import RunOptions
from democli.pipeline.filter import filter_episodes
from democli.synth import make_episode

from conftest import CONTRACT


def run(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    for i in range(10):
        ep = make_episode(5, i)[0]
        md = dict(ep.metadata, operator_id="op9", success=i < 6, failure_mode=None if i < 6 else "grasp_slip")
        write_episode(
            raw / f"episode_{i:06d}.h5",
            timestamps=ep.timestamps,
            observations=ep.observations,
            actions=ep.actions,
            metadata=md,
            observation_timestamps=ep.observation_timestamps,
            raw=ep.raw,
        )
    (raw / "contract.yaml").write_text(
        CONTRACT.read_text()
        .replace("min_per_cell: 3", "min_per_cell: 0")
        .replace("max_duration_variance: 0.2", "max_duration_variance: 10")
    )
    report = filter_episodes(raw, run=RunOptions(workers=0, cache_dir=None)).report
    return report, [{"code": "Q201", "key": "metadata/operator_id", "frames": None, "episode": None}]
