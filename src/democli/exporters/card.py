"""The dataset card (README.md in OUT): what the contract declares and what democli measured.

Deterministic: no wall-clock time; the date range comes from the episodes' own first
timestamps when they are epoch seconds.
"""

from __future__ import annotations

import datetime as dt
from collections import Counter

from democli.exporters import EpisodeInfo, Exporter, Job

EPOCH_MIN = 946684800.0  # 2000-01-01: smaller first timestamps are a relative clock, not a date

LOAD_HINT = {
    "lerobot": ("```python\nfrom lerobot.datasets.lerobot_dataset import LeRobotDataset\n"
                "ds = LeRobotDataset('democli/{name}', root='{root}', episodes={example})  # one split\n```"),
    "rlds": ("```python\nimport tensorflow_datasets as tfds\n"
             "ds = tfds.builder_from_directory('{root}/{name}/1.0.0').as_dataset(split='train')\n```"),
    "robomimic": ("robomimic config: `train.data = '{root}/dataset.hdf5'`, `train.hdf5_filter_key = 'train'`, "
                  "`train.hdf5_validation_filter_key = 'valid'`."),
    "act": "ACT's `load_data(dataset_dir='{root}/train', num_episodes=N, ...)` reads `episode_N.hdf5`.",
    "diffusion-policy": ("```python\nfrom diffusion_policy.common.replay_buffer import ReplayBuffer\n"
                         "rb = ReplayBuffer.copy_from_path('{root}/replay_buffer.zarr')\n```"),
}


def _table(rows: list[tuple], head: tuple) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _dates(episodes: list[EpisodeInfo]) -> str:
    starts = [e.start_time for e in episodes if e.start_time is not None and e.start_time > EPOCH_MIN]
    if not starts:
        return "not recorded (the timestamps are not wall-clock seconds)"
    day = lambda t: dt.datetime.fromtimestamp(t, dt.timezone.utc).date().isoformat()  # noqa: E731
    return f"{day(min(starts))} to {day(max(starts))} (UTC, from the episodes' first timestamps)"


def render(job: Job, exporter: Exporter, episodes: list[EpisodeInfo], provenance: dict, split: str | None) -> str:
    c, lay = job.contract, job.layout
    frames = sum(e.frames for e in episodes)
    hours = frames / lay.hz / 3600.0
    title = f"{job.name}" + (f" ({split} split)" if split else "")
    out = [f"# {title}", "",
           f"Exported by democli {provenance['democli']} as **{exporter.name}** ({exporter.description}) from "
           f"the version `{provenance['source']['name']}` (dataset.json sha256 "
           f"`{provenance['source']['manifest_sha256']}`), contract {c.name} {c.version} "
           f"(sha256 `{c.sha256}`).", ""]
    robot = c.robot or {}
    out += ["## Robot", "", _table([(k, v) for k, v in sorted(robot.items())] or [("platform", "not declared")],
                                   ("field", "value")), "",
            f"Control rate: {lay.hz:g} Hz; frame i is at i / {lay.hz:g} s. The measured times (seconds since "
            "each episode's first frame) travel as an extra feature (`timestamp_measured` in LeRobot, "
            "the same name elsewhere).", ""]
    rows = []
    for vec, parts in (("state", lay.state), ("action", lay.action)):
        for p in parts:
            spec = c.keys[p.path]
            rows.append((vec, f"{p.start}:{p.stop}", p.path, p.units or "", p.frame or "",
                         spec.kind if spec.group == "actions" else "", spec.dtype))
    out += ["## Observations and actions", "", _table(rows, ("vector", "dims", "key", "units", "frame", "kind",
                                                             "source dtype")), "",
            "Dimension names: state " + ", ".join(f"`{n}`" for n in lay.state_names) + "; action "
            + ", ".join(f"`{n}`" for n in lay.action_names) + ".", ""]
    if lay.images:
        cams = c.cameras or {}
        out += [_table([(cam, path, "x".join(map(str, lay.image_shapes[cam])),
                         (cams.get(cam) or {}).get("model", "")) for path, cam in lay.images],
                       ("camera", "key", "shape", "model")), ""]
    if provenance.get("float64_narrowed"):
        out += ["float64 source keys are stored as float32: " + ", ".join(provenance["float64_narrowed"]) + ".", ""]
    splits = Counter(e.split for e in episodes)
    out += ["## Contents", "",
            f"{len(episodes)} episodes, {frames} frames, {hours:.3f} hours at the control rate.", "",
            _table([(s, splits[s], sum(e.frames for e in episodes if e.split == s))
                    for s in ("train", "val", "test") if splits[s]], ("split", "episodes", "frames")), ""]
    tasks = Counter(e.task for e in episodes)
    out += ["Per task:", "", _table(sorted(tasks.items()), ("task", "episodes")), ""]
    ops = Counter(str(e.metadata.get("operator_id", "unknown")) for e in episodes)
    out += ["Per operator:", "", _table(sorted(ops.items()), ("operator", "episodes")), ""]
    succ = Counter(str(e.metadata.get("success")) for e in episodes if "success" in e.metadata)
    if succ:
        out += ["Success flags: " + ", ".join(f"{k}: {v}" for k, v in sorted(succ.items())) + ".", ""]
    out += [f"Date range: {_dates(episodes)}.", ""]
    load = LOAD_HINT.get(exporter.name, "").format(name=job.name, root="OUT", example="[0, 1, 2]")
    out += ["## Splits", "",
            "Episodes are written train, then val, then test (each in id order); `episode_map.json` maps each "
            "democli episode id to its place in this export and `splits.json` is the source's assignment."]
    if exporter.name == "lerobot":
        out += ["", "lerobot reads nothing from `info.json`'s `splits`: " + (
            "this is one split's own dataset." if split else
            "load one split by passing its episode indices (the ranges in `meta/info.json` `splits`) as "
            "`episodes=[...]`, or export with `--split-layout separate`.")]
    out += ["", load, ""]
    st = provenance["stats"]
    out += ["## Normalisation", "",
            "Statistics are over the **train** split only and are the same in every split's export, so evaluation "
            "normalises like training. Per-key policies: default `" + c.normalize_default + "`"
            + ("; " + ", ".join(f"{k}: {v}" for k, v in sorted(c.normalize_keys.items())) if c.normalize_keys else "")
            + ". std is the population std; image statistics are per channel in [0, 1], shaped (3, 1, 1).",
            "",
            "Quantiles (q01 … q99) come from democli normalize's fixed-width histogram over all train frames "
            "(within the recorded bin width of the true quantile; not lerobot's average of per-episode "
            "quantiles); keys normalize skipped (policy none: " + (", ".join(st["computed_by_export"]) or "none")
            + ") were measured by export with the same accumulator. Per-episode statistics in the "
            "export's episode metadata are exact.", ""]
    verified = "consumer-verified by " + exporter.consumer if exporter.consumer_verified else \
        "layout-checked, not consumer-verified (" + exporter.consumer + " is not on a package registry)"
    limits = list((c.card or {}).get("known_limitations") or [])
    out += ["## Known limitations", ""] + [f"- {x}" for x in limits] + [f"- This format is {verified}."]
    if job.video:
        out += [f"- Video frames are lossy ({job.codec_name}); pixel values differ from the source within the "
                "tolerance stated in docs/export.md."]
    out += [""]
    card = c.card or {}
    extra = [(k, v) for k, v in sorted(card.items()) if k not in ("license", "known_limitations")]
    if extra:
        out += ["## Collection", "", _table(extra, ("field", "value")), ""]
    out += ["## Licence", "", str(card.get("license") or "not declared in the contract"), ""]
    return "\n".join(out)
