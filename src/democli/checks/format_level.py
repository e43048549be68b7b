"""F2xx: what a dataset's own metadata declares against what its files hold.

These rules make sense only for one layout (LeRobot ``info.json`` totals, RLDS shard lengths,
robomimic ``@total``). The reader gathers the facts when the input is listed
(``Input.facts``, plain data); each rule here is a pure function of those facts, run once
per input by ``format_findings``. F207 is also raised per record by the RLDS reader.
"""

from __future__ import annotations

from typing import Callable, Iterable, Iterator

from democli.checks.base import REGISTRY, Finding, framework_rule

MAX_LISTED = 3  # file names quoted in one message before "and N more"

_CHECKS: list[tuple[str, Callable[[dict], Iterable[tuple[str | None, str | None, str]]]]] = []


def format_rule(code: str, name: str, severity: str):
    """Register an F2xx rule: ``func(facts) -> Iterable[(episode, key, message)]``."""

    def wrap(func):
        framework_rule(code, name, severity)(func)
        _CHECKS.append((code, func))
        return func

    return wrap


def _is_count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _listed(items: list[str]) -> str:
    head = ", ".join(items[:MAX_LISTED])
    return head + (f" and {len(items) - MAX_LISTED} more" if len(items) > MAX_LISTED else "")


def _parts(facts: dict | None, fmt: str) -> Iterator[dict]:
    """The facts of one format: the input's own, or each file's (a folder of robomimic files)."""
    if not facts:
        return
    if facts.get("format") == fmt:
        yield facts
    for rel, sub in sorted((facts.get("files") or {}).items()):
        if sub.get("format") == fmt:
            yield {**sub, "file": rel}


@format_rule("F201", "format.declared_totals", "error")
def declared_totals(facts: dict):
    """LeRobot ``meta/info.json`` totals (``total_episodes``, ``total_frames``, ``total_videos``) or an
    episode's declared ``length`` differ from what the data files hold.

    A subset cut from a larger dataset often keeps the parent's info.json; loaders that trust
    the totals then index past the end, and dataset cards quote the wrong size.
    Bad: ``total_frames: 14983`` over data files holding 899 rows.
    """
    for f in _parts(facts, "lerobot"):
        d, found = f["declared"], f["found"]
        # Episodes left out as F108 (a data file leading out of the folder) were never read: they
        # count as their metadata declares them, and a total that cannot be counted is not compared.
        unread = (f.get("unread") or {}).get("episodes")
        also = f", counting the {unread} episodes left out (F108) at their declared length" if unread else ""
        for key, have, what in (
            ("total_episodes", found["episodes_data"], "the data holds {} episodes"),
            ("total_frames", found["frames"], "the data holds {} frames"),
            ("total_videos", found["videos"], "the episodes and video features give {}"),
        ):
            value = d.get(key)
            if value is None or have is None:
                continue
            if not _is_count(value):
                yield (
                    None,
                    "meta/info.json",
                    (f"info.json declares {key} {value!r:.40}, not a count; " + what.format(have) + also),
                )
            elif int(value) != have:
                yield None, "meta/info.json", f"info.json declares {key} {value}, " + what.format(have) + also
        if (
            found["episodes_meta"]
            and found["episodes_data"] is not None
            and found["episodes_meta"] != found["episodes_data"]
        ):
            yield (
                None,
                "meta/episodes",
                (
                    f"the episode metadata lists {found['episodes_meta']} episodes, "
                    f"the data holds {found['episodes_data']}"
                ),
            )
        for row in f["lengths"]:
            what = row.get("what", "length")
            yield (
                row["episode"],
                None,
                (f"episode metadata {what} says {row['declared']} frames, the data holds {row['found']}"),
            )


@format_rule("F202", "format.splits", "error")
def splits(facts: dict):
    """A split range declared in LeRobot ``info.json`` (``splits: {train: "0:50"}``) names episodes
    that are not in the dataset, or leaves present episodes out of every split.

    Training code that slices episodes by the declared range silently trains on fewer
    episodes than it was told, or fails when it reaches one that is not there.
    """
    for f in _parts(facts, "lerobot"):
        declared = f["declared"].get("splits") or {}
        if not isinstance(declared, dict):
            yield None, "splits", f'splits is {declared!r:.40}, not an object like {{"train": "0:50"}}'
            continue
        present = set(f["episode_indices"])
        ranges = []
        for name, text in sorted(declared.items()):
            try:
                a, b = (int(x) for x in str(text).split(":"))
            except ValueError:
                yield None, f"splits.{name}", f"split {name} is {text!r}, not a range like '0:50'"
                continue
            ranges.append((a, b))
            # counted from the present episodes, not by walking the range: a junk '0:10**12' is cheap
            inside = sum(1 for i in present if a <= i < b)
            if max(0, b - a) > inside:
                yield (
                    None,
                    f"splits.{name}",
                    (
                        f"split {name} is declared as {text} but {b - a - inside} of its "
                        f"{b - a} episodes are not in the dataset "
                        f"({len(present)} episodes present)"
                    ),
                )
        if declared:
            left = sorted(i for i in present if not any(a <= i < b for a, b in ranges))
            if left:
                yield None, "splits", f"{len(left)} episodes are in no declared split (first: {left[0]})"


@format_rule("F203", "format.declared_file_missing", "error")
def declared_file_missing(facts: dict):
    """A file the dataset's metadata declares is missing: a LeRobot video or data file.

    The video of a ``video`` feature, or the parquet file ``data_path`` gives for an episode.
    A dataset copied without its ``videos/`` folder loads its tabular part and fails at the
    first frame a training loader asks for. Reported once per feature (or data file) with the
    count; an episode whose data file is missing is not listed, so nothing else checks it.
    """
    for f in _parts(facts, "lerobot"):
        for rel, ids in sorted((f.get("data_missing") or {}).items()):
            yield (
                None,
                rel,
                (
                    f"data file {rel} of {len(ids)} episodes ({_listed(ids)}) is missing; "
                    f"info.json data_path and the episode metadata point to it"
                ),
            )
        for key, v in sorted(f["videos"].items()):
            if v["missing"]:
                yield (
                    None,
                    key,
                    (
                        f"{len(v['missing'])} of {v['declared']} declared video files of {key} are "
                        f"missing: {_listed(v['missing'])}"
                    ),
                )


@format_rule("F211", "format.video_mismatch", "error")
def video_mismatch(facts: dict):
    """A video's frame count or duration disagrees with the episodes it is declared to hold.

    Read from the MP4's boxes (``mdhd``, ``stts``) without decoding: a re-encoded or cut
    video shifts every later frame against its state and action, silently.
    """
    for f in _parts(facts, "lerobot"):
        for key, v in sorted(f["videos"].items()):
            for message in v.get("mismatched", []):
                yield None, key, message


@format_rule("F212", "format.v3_placeholder_in_v21", "error")
def v3_placeholder_in_v21(facts: dict):
    """A LeRobot v2.1 ``info.json`` path template uses a v3.0 placeholder (``{chunk_index}``,
    ``{file_index}``): LeRobot v2.1 formats ``data_path`` with ``episode_chunk`` and
    ``episode_index`` only, and fails with a KeyError on the first episode.

    Bad: ``data_path: data/chunk-{chunk_index:03d}/episode_{episode_index:06d}.parquet`` in a
    v2.1 dataset. Good: ``data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet``.
    """
    for f in _parts(facts, "lerobot"):
        for t in (f.get("layout") or {}).get("templates", []):
            yield (
                None,
                f"meta/info.json:{t['key']}",
                (
                    f"info.json {t['key']} {t['template']!r} uses a v3.0 placeholder in a {f.get('version')} "
                    f"dataset; LeRobot v2.1 cannot format it (use {{episode_chunk}})"
                ),
            )


@format_rule("F213", "format.required_columns", "error")
def required_columns(facts: dict):
    """A LeRobot data file lacks a column the loader indexes rows by: ``index`` (the global row),
    ``frame_index`` (the row within its episode) or ``task_index`` (its task).

    Checked on the schemas of the first data files (``SCHEMA_SAMPLE`` in formats/lerobot/facts.py): a
    writer that drops a column drops it everywhere. A column info.json declares but the data
    lacks is F204's; this rule names the ones missing from both. The episode's rows can still be read by
    democli; LeRobot fails when it builds its index.
    """
    for f in _parts(facts, "lerobot"):
        layout = f.get("layout") or {}
        for col, files in sorted((layout.get("missing_columns") or {}).items()):
            yield (
                None,
                col,
                (
                    f"column {col} is missing from {len(files)} of {layout.get('schemas_read')} data "
                    f"files checked ({_listed(files)}); LeRobot indexes rows by it"
                ),
            )


@format_rule("F214", "format.episodes_stats_missing", "warning")
def episodes_stats_missing(facts: dict):
    """A LeRobot v2.1 dataset has no ``meta/episodes_stats.jsonl``: the per-episode statistics
    v2.1 introduced, which LeRobot aggregates into the dataset's statistics and needs to
    subset or merge episodes. A v2.0 dataset converted by hand often lacks it.
    """
    for f in _parts(facts, "lerobot"):
        if (f.get("layout") or {}).get("episodes_stats_missing"):
            yield (
                None,
                "meta/episodes_stats.jsonl",
                (
                    f"meta/episodes_stats.jsonl is missing in a {f.get('version')} dataset; LeRobot v2.1 reads "
                    f"per-episode statistics from it (recompute them with LeRobot's conversion script)"
                ),
            )


@format_rule("F215", "format.stray_index_column", "info")
def stray_index_column(facts: dict):
    """A LeRobot data file carries pandas' ``__index_level_0__`` column: a DataFrame written
    with its index. Harmless to loaders that select their columns, but it is not a feature,
    costs space, and shows the file was written outside LeRobot's writer.
    """
    for f in _parts(facts, "lerobot"):
        files = (f.get("layout") or {}).get("stray_index") or []
        if files:
            yield (
                None,
                "__index_level_0__",
                (f"{len(files)} data files carry a pandas __index_level_0__ column ({_listed(files)})"),
            )


@format_rule("F204", "format.feature_shape", "error")
def feature_shape(facts: dict):
    """A feature's stored shape or dtype differs from what the dataset's metadata declares.

    LeRobot loaders build their buffers from ``info.json``; a 19-D state declared as 20-D,
    float64 stored as float32, or a video whose declared shape (channel-first ``[3, 720,
    960]`` or ``[720, 960, 3]``) disagrees with its video info breaks them at load time.
    """
    for f in _parts(facts, "lerobot"):
        for p in f["shapes"]:
            yield None, p["feature"], p["message"]


@format_rule("F205", "format.stale_stats", "warning")
def stale_stats(facts: dict):
    """The dataset's statistics are missing, or disagree with the data recomputed on a sample.

    Normalisation statistics left from before episodes were added, removed or edited are a
    silent bug: the policy trains on mis-scaled inputs and nothing fails. Per-episode
    statistics are recomputed on the first episodes; the global ``stats.json`` must bound
    them and count the data's frames.
    """
    for f in _parts(facts, "lerobot"):
        s = f["stats"]
        # a v2.1 dataset without episodes_stats.jsonl is F214's
        if not s["global"] and not s["per_episode"] and not (f.get("layout") or {}).get("episodes_stats_missing"):
            yield None, "meta/stats.json", "no statistics: neither meta/stats.json nor per-episode statistics"
        for p in s["problems"]:
            yield p.get("episode"), p.get("feature"), p["message"]


@format_rule("F206", "format.shard_lengths", "error")
def shard_lengths(facts: dict):
    """RLDS ``dataset_info.json`` ``shardLengths`` differ from the records the shards hold, or a
    declared shard file is missing.

    TFDS trusts these counts for splitting and progress; a shard rewritten without updating
    them yields fewer (or more) episodes than the dataset claims.
    """
    for f in _parts(facts, "rlds"):
        for s in f["shards"]:
            if s.get("link_out"):
                continue  # a link out of the folder, not read: F108 names it
            if s.get("missing"):
                yield None, s["file"], f"declared shard {s['file']} is missing"
            elif s.get("declared") is not None and s["declared"] != s["records"]:
                yield (
                    None,
                    s["file"],
                    (f"dataset_info.json declares {s['declared']} records for {s['file']}, it holds {s['records']}"),
                )


@format_rule("F207", "format.record_corrupt", "error")
def record_corrupt(facts: dict):
    """A TFRecord record fails its CRC32C check or is cut short.

    The length and the payload of every record carry a masked CRC32C; a mismatch means the
    bytes changed after writing (a bad copy, a truncated upload). A broken length ends the
    shard there: later records cannot be found.
    """
    for f in _parts(facts, "rlds"):
        for s in f["shards"]:
            if s.get("framing_error"):
                yield None, s["file"], s["framing_error"]


@format_rule("F208", "format.robomimic_counts", "error")
def robomimic_counts(facts: dict):
    """A robomimic file's ``/data@total`` or a demo's ``@num_samples`` differ from its arrays.

    robomimic's loader sizes its index from these attributes; wrong values make it sample
    past a demo's end or skip frames.
    """
    for f in _parts(facts, "robomimic"):
        # a folder's episode ids are the file's id and the demo (formats.list_input): a.hdf5 -> a__demo_0
        from democli.formats import episode_id  # the readers' package: imported when a fact needs it

        prefix = f"{episode_id(f['file'])}__" if f.get("file") else ""
        counted = sum(f["actions"].values())
        total = f.get("total")
        if isinstance(total, str):  # not a whole number: its spelling (formats.robomimic.declared_count)
            yield None, "data@total", f"/data@total is {total}, not a count; the demos hold {counted} actions"
        elif total is not None and total != counted:
            yield None, "data@total", f"/data@total is {total}, the demos hold {counted} actions"
        for demo in f["demos"]:
            n, a = f["num_samples"].get(demo), f["actions"].get(demo)
            if isinstance(n, str):
                yield (
                    prefix + demo,
                    f"{demo}@num_samples",
                    f"{demo}@num_samples is {n}, not a count; its actions hold {a}",
                )
            elif n is not None and a is not None and n != a:
                yield prefix + demo, f"{demo}@num_samples", f"{demo}@num_samples is {n}, its actions hold {a}"


@format_rule("F209", "format.mask_unknown_demo", "error")
def mask_unknown_demo(facts: dict):
    """A robomimic ``mask/<filter_key>`` names demos the file does not hold.

    Filter keys are how robomimic files carry their train/valid split; a key naming a demo
    that was deleted fails robomimic's loader, or silently shrinks the split.
    """
    for f in _parts(facts, "robomimic"):
        present = set(f["demos"])
        for key, demos in sorted(f["masks"].items()):
            absent = [d for d in demos if d not in present]
            if absent:
                yield None, f"mask/{key}", f"mask/{key} names {len(absent)} demos not in /data: {_listed(absent)}"


@format_rule("F210", "format.derived_clock", "info")
def derived_clock(facts: dict):
    """The layout stores no timestamps (robomimic, ALOHA, grouped files without them): democli
    uses ``control_hz`` ticks as the clock.

    Said once per input. Checks of a real clock (gaps, frame drops, rate) pass trivially on
    such a clock; they say nothing about how the data was recorded.
    """
    if facts.get("derived_clock") or any(sub.get("derived_clock") for sub in (facts.get("files") or {}).values()):
        yield (
            None,
            "timestamps",
            (
                "the input stores no timestamps; they are derived from the contract's "
                "control_hz, so time checks cannot see the recording's real clock"
            ),
        )


def format_findings(facts: dict | None) -> list[Finding]:
    """Every F2xx finding of one input, at default severity."""
    if not facts:
        return []
    out = []
    # A data file no listed episode points to is opened by no worker, so its F101 is said here.
    for f in _parts(facts, "lerobot"):
        for rel, why in sorted((f.get("unreadable_unlisted") or {}).items()):
            out.append(Finding("F101", REGISTRY["F101"].severity, None, rel, None, f"cannot read {rel}: {why}"))
    for code, func in _CHECKS:
        for episode, key, message in func(facts):
            out.append(Finding(code, REGISTRY[code].severity, episode, key, None, message))
    return out


@format_rule("F216", "format.fps", "error")
def declared_fps(facts: dict):
    """LeRobot ``meta/info.json`` declares an ``fps`` that is no rate: zero, negative, NaN or
    infinite. Loaders build the frame clock and video queries from it (``1 / fps`` steps), so
    such a dataset cannot be indexed by time. democli derives no clock from it.
    """
    for f in _parts(facts, "lerobot"):
        if f.get("fps_invalid") is not None:
            yield (
                None,
                "meta/info.json",
                (
                    f"info.json declares fps {f['fps_invalid']:.40}; a frame rate is a "
                    "finite number above 0 (the recording's control rate, e.g. 30)"
                ),
            )
