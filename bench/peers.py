"""democli against the tools a LeRobot user would pick instead, on the same LeRobot v3.0 files.

    python bench/peers.py [--episodes 100 2000] [--repeats 3] [--lint-max 100] [--work DIR] [--json F]
    python bench/peers.py --quick          # 100 episodes only
    python bench/peers.py --baseline DIR   # (internal) the plain pyarrow read, run as its own process

Datasets come from bench/lerobot_data.py: 14-D state, 7-D action, no images, 300 frames per
episode, 11 fault kinds injected with a ground truth (faults.json). Each figure is a separate
process, timed with its whole process tree's peak RSS sampled:
  pyarrow         a plain pyarrow read of exactly what democli validate reads (every data file's
                  feature and index columns, the episode metadata, each episode's arrays as numpy)
  democli         `democli validate -j 2 --no-cache` with the dataset's contract; near duplicates are
                  dedup's job (`democli dedup`, timed on its own); democli-j0 the same in-process
  lerobot-doctor  `lerobot-doctor check DIR --json` (0.2.0)
  lerobot-lint    `lelint check DIR --no-video --json F` (0.1.1), only up to --lint-max episodes: it
                  opens one LeRobotDataset per episode
and which injected faults each one names (the fault kind's check and the faulty episode).
normalize vs lerobot's stats: `democli normalize --all-episodes` against `lerobot-edit-dataset
--operation.type recompute_stats` on the same data without faults; quantile error of each against
exact numpy quantiles over every frame.

The peers run in the lerobot interop environment (.venv-interop/lerobot, Python 3.12 with
lerobot 0.6.1); they are installed there from interop/requirements-peers.txt when missing. Without
that environment the peer figures are skipped, loudly, and democli's own are still measured.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import DEMOCLI, INTEROP_LEROBOT, ROOT, env, finish, fmt, measure, summary  # noqa: E402

import lerobot_data  # noqa: E402

LEVELS = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
FEATURES = {"observation.state": "observations/state", "action": "actions/action"}

# Which finding names each fault kind, per tool: democli rule codes; lerobot-doctor message
# patterns; lerobot-lint check ids. A fault counts as found only when the tool names the kind and
# (for per-episode kinds) the faulty episode.
DEMOCLI_CODES = {
    "nan": {"V101"},
    "duplicate_timestamp": {"T101"},
    "dropped_frames": {"T102", "T103"},
    "constant_dimension": {"V201"},
    "out_of_range_action": {"V102"},
    "near_duplicate": {"Q302"},
    "saturation": {"V103"},
    "jerk": {"Q101"},
    "length_mismatch": {"F201"},
    "idle": {"T107"},
    "short_episode": {"T104"},
}
DOCTOR_PATTERNS = {
    "nan": r"\bNaN\b",
    "duplicate_timestamp": r"non-monotonic",
    "dropped_frames": r"dropped frame",
    "constant_dimension": r"constant|zero variance",
    "out_of_range_action": r"out of range|outside",
    "near_duplicate": r"near-duplicate",
    "saturation": r"clipping|at (minimum|maximum)",
    "jerk": r"jump|jerk|spike",
    "length_mismatch": r"length mismatch",
    "idle": r"frozen|stuck|idle",
    "short_episode": r"short",
}
LINT_CHECKS = {
    "nan": {"NAN", "NON_FINITE"},
    "duplicate_timestamp": {"TIMESTAMP_NON_MONOTONIC"},
    "dropped_frames": {"FRAME_DROPS"},
    "constant_dimension": {"DEAD_JOINT"},
    "out_of_range_action": {"ACTION_RANGE_MISMATCH"},
    "near_duplicate": {"LOW_DIVERSITY"},
    "saturation": {"SATURATED_JOINT"},
    "jerk": {"DISCONTINUITY", "JITTER"},
    "length_mismatch": {"VIDEO_LENGTH_MISMATCH"},
    "idle": {"FROZEN_STATE"},
    "short_episode": {"SHORT_EPISODE", "DURATION_OUTLIER"},
}
DATASET_LEVEL = {"constant_dimension"}


# -- the I/O baseline ---------------------------------------------------------------------------------


def baseline_bulk(root: Path) -> int:
    """The same files' columns decoded by pyarrow in bulk, with no per-episode numpy arrays."""
    import pyarrow.parquet as pq

    columns = ["observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"]
    return sum(
        pq.read_table(f, columns=columns).num_rows for f in sorted((root / "data").glob("chunk-*/file-*.parquet"))
    )


def baseline(root: Path) -> int:
    """Read what democli validate reads, the plain way: returns the frames read."""
    import numpy as np
    import pyarrow.parquet as pq

    json.loads((root / "meta" / "info.json").read_text())
    for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        pq.read_table(f).to_pylist()
    pq.read_table(root / "meta" / "tasks.parquet")
    frames = 0
    columns = ["observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"]
    for f in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        table = pq.read_table(f, columns=columns)
        idx = table.column("episode_index").to_numpy()
        values, first, counts = np.unique(idx, return_index=True, return_counts=True)
        for a, n in zip(first.tolist(), counts.tolist()):
            part = table.slice(a, n)
            for name in ("observation.state", "action"):
                col = part.column(name).combine_chunks()
                col.flatten().to_numpy().reshape(n, -1)
            part.column("timestamp").to_numpy().astype(np.float64)
            frames += n
    return frames


# -- running each tool -----------------------------------------------------------------------------------


def peer_env() -> tuple[Path | None, str]:
    """The interop venv's bin folder with both peers installed, or None and why not."""
    python = INTEROP_LEROBOT / "bin" / "python"
    if not python.is_file():
        return None, (
            "no lerobot interop environment at .venv-interop/lerobot (make test-interop creates "
            "it); peer figures skipped"
        )
    missing = [tool for tool in ("lerobot-doctor", "lelint") if not (INTEROP_LEROBOT / "bin" / tool).is_file()]
    if missing:
        req = ROOT / "interop" / "requirements-peers.txt"
        print(f"  installing the peers into .venv-interop/lerobot from {req.relative_to(ROOT)}", flush=True)
        proc = subprocess.run(
            [str(INTEROP_LEROBOT / "bin" / "pip"), "install", "-q", "-r", str(req)], capture_output=True, text=True
        )
        if proc.returncode != 0:
            return None, f"pip install -r {req.relative_to(ROOT)} failed: {proc.stderr.strip()[-600:]}"
    return INTEROP_LEROBOT / "bin", ""


def peer_environ() -> dict:
    # Offline: a local path must never turn into a Hub download, and timing must not include one.
    return env({"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TQDM_DISABLE": "1"})


def found_democli(report: dict, dedup_report: dict, truth: dict) -> dict[str, list[str]]:
    hits = {(f["code"], f["episode"]) for f in report["findings"] + dedup_report["findings"]}
    codes = {c for c, _ in hits}
    return _score(
        truth,
        lambda kind, ep: (
            bool(DEMOCLI_CODES[kind] & codes) if ep is None else any((c, ep) in hits for c in DEMOCLI_CODES[kind])
        ),
    )


def found_doctor(report: dict, truth: dict) -> dict[str, list[str]]:
    messages = [
        m["message"] for c in report.get("checks", []) for m in c.get("messages", []) if m.get("severity") != "PASS"
    ]

    def named(kind, ep):
        pattern = re.compile(DOCTOR_PATTERNS[kind], re.I)
        relevant = [m for m in messages if pattern.search(m)]
        if ep is None:
            return bool(relevant)
        index = str(int(ep.split("_")[1]))
        return any(re.search(rf"(?<![\d.=]){index}(?![\d.])", m) for m in relevant)

    return _score(truth, named)


def found_lint(report: dict, truth: dict) -> dict[str, list[str]]:
    hits = {(f["check"], f.get("episode")) for f in report.get("findings", [])}
    checks = {c for c, _ in hits}
    return _score(
        truth,
        lambda kind, ep: (
            bool(LINT_CHECKS[kind] & checks)
            if ep is None
            else any((c, int(ep.split("_")[1])) in hits for c in LINT_CHECKS[kind])
        ),
    )


def _score(truth: dict, named) -> dict[str, list[str]]:
    """kind -> the injected instances the tool named (episode ids, or 'dataset')."""
    out = {}
    for kind in truth["kinds"]:
        if kind in DATASET_LEVEL:
            out[kind] = ["dataset"] if named(kind, None) else []
        else:
            out[kind] = [ep for ep in truth["faults"][kind] if named(kind, ep)]
    return out


def kinds_found(found: dict, truth: dict) -> list[str]:
    """Kinds of which every injected instance was named."""
    return sorted(k for k, v in found.items() if v and (k in DATASET_LEVEL or len(v) == len(truth["faults"][k])))


def bench_faults(n: int, repeats: int, work: Path, peers: Path | None, lint_max: int, lint_repeats: int) -> dict:
    folder = work / f"lerobot-{n}"
    if not (folder / "faults.json").is_file():
        shutil.rmtree(folder, ignore_errors=True)
        t0 = time.perf_counter()
        lerobot_data.build(folder, n)
        print(f"  generated {n} x 300 frames in {time.perf_counter() - t0:.1f} s", flush=True)
    truth = json.loads((folder / "faults.json").read_text())
    contract = folder / "contract.yaml"
    out: dict = {"episodes": n, "times": {}, "rss_mb": {}, "found": {}, "notes": {}}
    runs: dict[str, list[dict]] = {}
    baseline_cmd = [sys.executable, str(Path(__file__).resolve()), "--baseline", str(folder)]
    validate_cmd = DEMOCLI + [
        "validate",
        str(folder),
        "--contract",
        str(contract),
        "--no-cache",
        "-j",
        "2",
        "--report-format",
        "json",
    ]
    validate_j0_cmd = [
        *validate_cmd[: validate_cmd.index("-j") + 1],
        "0",
        *validate_cmd[validate_cmd.index("-j") + 2 :],
    ]
    dedup_cmd = DEMOCLI + ["dedup", str(folder), "--contract", str(contract), "-j", "2", "--report-format", "json"]
    tools = [
        ("pyarrow", baseline_cmd, None),
        ("pyarrow-bulk", baseline_cmd[:-2] + ["--baseline-bulk", str(folder)], None),
        ("democli", validate_cmd, None),
        ("democli-j0", validate_j0_cmd, None),
        ("democli-dedup", dedup_cmd, None),
    ]
    if peers is not None:
        tools.append(
            ("lerobot-doctor", [str(peers / "lerobot-doctor"), "check", str(folder), "--json"], peer_environ())
        )
        if n <= lint_max:
            tools.append(
                (
                    "lerobot-lint",
                    [str(peers / "lelint"), "check", str(folder), "--no-video", "--json", str(work / f"lint-{n}.json")],
                    peer_environ(),
                )
            )
    measure(baseline_cmd)  # warm the page cache for everyone
    for rep in range(repeats):
        for name, cmd, environ in tools:
            if name == "lerobot-lint" and rep >= lint_repeats:
                continue  # about 0.3-0.6 s an episode: fewer repeats keep the quick run quick
            r = measure(cmd, ok=(0, 1, 2), environ=environ)
            runs.setdefault(name, []).append(r)
            print(
                f"    {name:<15} {r['s']:7.2f} s  CPU {r['cpu_s']:7.2f} s  RSS {r['rss_mb']:5.0f} MB  PSS {r['pss_mb']:5.0f} MB  "
                f"(exit {r['rc']})",
                flush=True,
            )
    for name, rs in runs.items():
        out["times"][name] = summary([r["s"] for r in rs])
        out.setdefault("cpu_s", {})[name] = summary([r["cpu_s"] for r in rs])
        out["rss_mb"][name] = summary([r["rss_mb"] for r in rs])
        out.setdefault("pss_mb", {})[name] = summary([r["pss_mb"] for r in rs])
    last = {name: rs[-1] for name, rs in runs.items()}
    report = json.loads(last["democli"]["stdout"])
    dedup_report = json.loads(last["democli-dedup"]["stdout"])
    out["found"]["democli"] = found_democli(report, dedup_report, truth)
    if "lerobot-doctor" in last:
        try:
            out["found"]["lerobot-doctor"] = found_doctor(json.loads(last["lerobot-doctor"]["stdout"]), truth)
        except ValueError:
            out["notes"]["lerobot-doctor"] = "no JSON report: " + last["lerobot-doctor"]["stderr"].decode()[-300:]
    if "lerobot-lint" in last:
        lint_path = work / f"lint-{n}.json"
        if lint_path.is_file():
            lint = json.loads(lint_path.read_text())
            out["found"]["lerobot-lint"] = found_lint(lint, truth)
            crashed = sorted({f["check"] for f in lint.get("findings", []) if f["check"].endswith("_CRASHED")})
            if crashed:
                out["notes"]["lerobot-lint"] = (
                    f"checks that crashed on every episode: {', '.join(crashed)} "
                    f"(they index the action by state joint; here action has 7 "
                    f"dims and state 14)"
                )
        else:
            out["notes"]["lerobot-lint"] = "no JSON report: " + last["lerobot-lint"]["stderr"].decode()[-300:]
    out["kinds_found"] = {tool: kinds_found(f, truth) for tool, f in out["found"].items()}
    med = {k: v["median"] for k, v in out["times"].items()}
    out["ratios"] = {
        "democli / pyarrow": med["democli"] / med["pyarrow"],
        "democli / pyarrow-bulk": med["democli"] / med["pyarrow-bulk"],
        "democli-j0 / pyarrow": med["democli-j0"] / med["pyarrow"],
    }
    for peer in ("lerobot-doctor", "lerobot-lint"):
        if peer in med:
            out["ratios"][f"{peer} / democli"] = med[peer] / med["democli"]
    cmed = {k: v["median"] for k, v in out["cpu_s"].items()}
    out["cpu_ratios"] = {k: cmed[k.split(" / ")[0]] / cmed[k.split(" / ")[1]] for k in out["ratios"]}
    out["truth"] = truth["faults"]
    return out


# -- normalize vs lerobot's recompute_stats -----------------------------------------------------------


def exact_quantiles(root: Path) -> dict[str, dict]:
    import numpy as np
    import pyarrow.parquet as pq

    out = {}
    tables = [pq.read_table(f, columns=list(FEATURES)) for f in sorted((root / "data").glob("chunk-*/*.parquet"))]
    for name in FEATURES:
        arr = np.concatenate(
            [t.column(name).combine_chunks().flatten().to_numpy().reshape(t.num_rows, -1) for t in tables]
        ).astype(np.float64)
        srt = np.sort(arr, axis=0)
        out[name] = {"sorted": srt, **{q: np.quantile(arr, p, axis=0) for q, p in LEVELS.items()}}
    return out


def quantile_errors(exact: dict, stats: dict, keyed, bin_width=None) -> dict:
    """Max |q - exact| over dimensions and levels, per feature, absolute and relative to the range; with
    bin_width, whether each lies within the documented bound (bin width plus the gap between the two
    order statistics numpy interpolates between)."""
    import numpy as np

    out = {}
    for name, ex in exact.items():
        s = stats[keyed(name)]
        srt = ex["sorted"]
        span = np.maximum(srt[-1] - srt[0], 1e-12)
        worst, worst_rel, within = 0.0, 0.0, True
        for q, p in LEVELS.items():
            got = np.asarray(s[q], dtype=np.float64).ravel()
            err = np.abs(got - ex[q])
            worst = max(worst, float(err.max()))
            worst_rel = max(worst_rel, float((err / span).max()))
            if bin_width is not None:
                pos = p * (len(srt) - 1)
                lo, hi = srt[int(np.floor(pos))], srt[int(np.ceil(pos))]
                bw = np.asarray(bin_width[keyed(name)], dtype=np.float64)
                within &= bool((err <= bw + (hi - lo) + 1e-9).all())
        out[name] = {
            "max_abs": worst,
            "max_rel_range": worst_rel,
            **({"within_bound": within} if bin_width is not None else {}),
        }
    return out


def bench_normalize(n: int, repeats: int, work: Path, peers: Path | None) -> dict:
    folder = work / f"lerobot-clean-{n}"
    if not (folder / "faults.json").is_file():
        shutil.rmtree(folder, ignore_errors=True)
        lerobot_data.build(folder, n, faults_on=False)
    version = work / f"lerobot-clean-{n}-v1"
    if not (version / "dataset.json").is_file():
        subprocess.run(
            DEMOCLI
            + [
                "validate",
                str(folder),
                "--contract",
                str(folder / "contract.yaml"),
                "-o",
                str(version),
                "--force",
                "--no-cache",
                "-j",
                "2",
            ],
            check=True,
            env=env(),
            stdout=subprocess.DEVNULL,
        )
    exact = exact_quantiles(folder)
    out: dict = {"episodes": n, "times": {}, "rss_mb": {}, "quantile_error": {}}
    runs: dict[str, list[dict]] = {}
    for _ in range(repeats):
        cmd = DEMOCLI + [
            "normalize",
            str(version),
            "--all-episodes",
            "-o",
            str(work / f"norm-{n}"),
            "--force",
            "-j",
            "2",
        ]
        runs.setdefault("democli", []).append(measure(cmd))
        if peers is not None:
            target = work / f"recomputed-{n}"
            shutil.rmtree(target, ignore_errors=True)
            shutil.rmtree(target.with_name(target.name + "_old"), ignore_errors=True)
            cmd = [
                str(peers / "lerobot-edit-dataset"),
                "--repo_id",
                f"bench/lerobot-clean-{n}",
                "--root",
                str(folder),
                "--new_root",
                str(target),
                "--operation.type",
                "recompute_stats",
            ]
            runs.setdefault("lerobot recompute_stats", []).append(measure(cmd, ok=(0,), environ=peer_environ()))
        for name, rs in runs.items():
            print(f"    {name:<24} {rs[-1]['s']:7.2f} s  {rs[-1]['rss_mb']:7.0f} MB", flush=True)
    for name, rs in runs.items():
        out["times"][name] = summary([r["s"] for r in rs])
        out["rss_mb"][name] = summary([r["rss_mb"] for r in rs])
        out.setdefault("pss_mb", {})[name] = summary([r["pss_mb"] for r in rs])
    ours = json.loads((work / f"norm-{n}" / "stats.json").read_text())
    out["quantile_error"]["democli"] = quantile_errors(
        exact, ours["features"], FEATURES.get, ours["quantiles"]["bin_width"]
    )
    if peers is not None:
        theirs = json.loads((work / f"recomputed-{n}" / "meta" / "stats.json").read_text())
        out["quantile_error"]["lerobot"] = quantile_errors(exact, theirs, lambda k: k)
        out["notes"] = (
            "lerobot's time includes copying the dataset to --new_root (it refuses to write in "
            "place without --operation.overwrite); its quantiles average per-episode quantiles"
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, nargs="+", default=[100, 2000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--lint-max", type=int, default=100, help="run lerobot-lint only up to this many episodes")
    ap.add_argument("--lint-repeats", type=int, default=None, help="lerobot-lint runs (default: --repeats)")
    ap.add_argument("--quick", action="store_true", help="100 episodes, 2 repeats, lerobot-lint once")
    ap.add_argument("--work", type=Path, default=None, help="keep generated data here between runs")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    ap.add_argument("--validate-only", action="store_true", help="skip the normalize comparison")
    ap.add_argument("--baseline", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--baseline-bulk", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.baseline is not None:
        print(baseline(args.baseline))
        return
    if args.baseline_bulk is not None:
        print(baseline_bulk(args.baseline_bulk))
        return
    if args.quick:
        args.episodes, args.repeats, args.lint_repeats = [100], 2, 1
    work = args.work or Path(tempfile.mkdtemp(prefix="democli-peers-"))
    work.mkdir(parents=True, exist_ok=True)
    peers, why = peer_env()
    if peers is None:
        print(f"\n*** PEERS SKIPPED: {why} ***\n", flush=True)
    results: dict = {"peers_skipped": why or None, "validate": [], "normalize": []}
    for n in args.episodes:
        print(f"\nvalidate vs peers, {n} episodes x 300 frames", flush=True)
        r = bench_faults(n, args.repeats, work, peers, args.lint_max, args.lint_repeats or args.repeats)
        results["validate"].append(r)
        for name in r["times"]:
            print(f"  {name:<15} {fmt(r['times'][name])}   peak RSS {fmt(r['rss_mb'][name], 'MB')}")
        for tool, kinds in r["kinds_found"].items():
            print(f"  {tool:<15} found {len(kinds)}/{len(lerobot_data.KINDS)} kinds: {', '.join(kinds)}")
        for name, value in r["ratios"].items():
            print(f"  ratio {name:<26} {value:6.2f}x")
        if args.validate_only:
            continue
        print(f"\nnormalize vs lerobot recompute_stats, {n} episodes", flush=True)
        nr = bench_normalize(n, args.repeats, work, peers)
        results["normalize"].append(nr)
        for name in nr["times"]:
            print(f"  {name:<24} {fmt(nr['times'][name])}   peak RSS {fmt(nr['rss_mb'][name], 'MB')}")
        for tool, errs in nr["quantile_error"].items():
            print(f"  {tool:<24} quantile error: {json.dumps(errs)}")
    finish(results, args.json, work, keep=args.work is not None)


if __name__ == "__main__":
    main()
