"""Run every benchmark and write bench/RESULTS.md.

    python bench/run.py [--quick] [--only NAME ...] [--resume]

Each comparison is its own script with its own CLI (run any of them by hand); this runs them one
after another as subprocesses, with the full or the --quick size set, keeps each one's printed
output in bench/results/<name>.txt and its figures in bench/results/<name>.json, measures memory
flatness itself (validate and normalize peak memory at two dataset sizes), and then writes
bench/RESULTS.md from the JSON files: the machine, the versions, the date, every figure and each
target, met or not with the reason. --resume keeps the results of scripts that already completed in
the same mode (a long run interrupted half-way need not start again); generated data is kept
under bench/out/ between runs. bench/report.py, when present, runs last like the others.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import DEMOCLI, INTEROP_LEROBOT, ROOT, children_cpu, cpu_model, env, loaded, measure, summary  # noqa: E402

BENCH = ROOT / "bench"
RESULTS = BENCH / "results"
WORK = BENCH / "out"

# name: (arguments for the full run, for --quick, whether the script takes --json PATH, time limit s)
SCRIPTS = {
    "peers": (["--episodes", "100", "2000", "--repeats", "3"], ["--quick"], True, 1500),
    "validate": (["--episodes", "200", "2000", "--repeats", "3"], ["--quick"], True, 900),
    "normalize": (["--episodes", "500", "2000", "--repeats", "3"], ["--quick"], False, 600),
    "dedup": (["--sizes", "1000,5000,20000"], ["--quick"], False, 600),
    "export": (["--episodes", "40"], ["--quick"], False, 400),
    "readers": ([], ["--quick"], False, 300),
    "ray": (["--episodes", "500", "--repeats", "3"], ["--quick"], True, 400),
    "probe": ([], ["--quick"], True, 600),
    "startup": (["--repeats", "5"], ["--quick"], True, 300),
    "dataset": ([], ["--quick"], True, 900),
}
WORKS = {
    "peers",
    "validate",
    "normalize",
    "export",
    "ray",
    "probe",
    "startup",
    "dataset",
}  # scripts that take --work DIR
MEMORY_SIZES = {"full": [500, 5000], "quick": [100, 500]}


def machine() -> dict:
    cpu = cpu_model()
    import psutil

    return {
        "cores": os.cpu_count(),
        "ram_gb": round(psutil.virtual_memory().total / 2**30, 1),
        "cpu": cpu,
        "os": platform.platform(),
        "python": sys.version.split()[0],
        "load_average": list(os.getloadavg()),
    }


def versions() -> dict:
    from importlib import metadata

    out = {}
    for pkg in ("democli", "numpy", "h5py", "pyarrow", "xxhash", "ray", "psutil"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    pip = INTEROP_LEROBOT / "bin" / "python"
    if pip.is_file():
        code = (
            "from importlib import metadata\nfor p in ('lerobot', 'lerobot-doctor', 'lerobot-lint', 'torch'):\n"
            "    try: print(p, metadata.version(p))\n    except metadata.PackageNotFoundError: print(p, '-')"
        )
        proc = subprocess.run([str(pip), "-c", code], capture_output=True, text=True)
        for line in proc.stdout.splitlines():
            name, _, version = line.partition(" ")
            out[f"{name} (interop venv)"] = version
    return out


def run_script(name: str, mode: str) -> dict:
    full, quick, takes_json, limit = SCRIPTS[name]
    path = BENCH / f"{name}.py"
    if not path.is_file():
        return {"name": name, "complete": False, "mode": mode, "error": f"bench/{name}.py is missing"}
    cmd = [sys.executable, str(path)] + (quick if mode == "quick" else full)
    fig = RESULTS / f"{name}.figures.json"
    if takes_json:
        cmd += ["--json", str(fig)]
    if name in WORKS:
        cmd += ["--work", str(WORK / name)]
    print(f"\n== {name}: {' '.join(cmd[1:])}", flush=True)
    load_before = list(os.getloadavg())
    cpu0 = children_cpu()
    t0 = time.perf_counter()
    log = RESULTS / f"{name}.txt"
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env(), cwd=ROOT, text=True)
        try:
            for line in proc.stdout:
                fh.write(line)
                sys.stdout.write("   " + line)
            proc.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        elapsed = time.perf_counter() - t0
    cpu = children_cpu() - cpu0
    shown = [str(Path(c).relative_to(ROOT)) if c.startswith(str(ROOT) + os.sep) else c for c in cmd[2:]]
    result = {
        "name": name,
        "mode": mode,
        "command": " ".join(["python", f"bench/{name}.py"] + shown),
        "rc": proc.returncode,
        "s": round(elapsed, 1),
        "cpu_s": round(cpu, 1),
        "complete": proc.returncode == 0,
        "load": [load_before, list(os.getloadavg())],
        "cpu": cpu_model(),
        "output": log.read_text()[-12000:],
    }
    if elapsed > limit:
        result["error"] = f"stopped after {limit} s"
    if takes_json and fig.is_file():
        result["figures"] = json.loads(fig.read_text())
    return result


def memory_flatness(mode: str) -> dict:
    """Peak memory of validate and normalize (-j 2) at two sizes of the same kind of LeRobot data."""
    import lerobot_data

    out: dict = {
        "name": "memory",
        "mode": mode,
        "sizes": MEMORY_SIZES[mode],
        "validate": {},
        "normalize": {},
        "cpu": cpu_model(),
    }
    load_before = list(os.getloadavg())
    cpu0 = children_cpu()
    t0 = time.perf_counter()
    for n in MEMORY_SIZES[mode]:
        folder = WORK / "memory" / f"lerobot-clean-{n}"
        if not (folder / "faults.json").is_file():
            shutil.rmtree(folder, ignore_errors=True)
            lerobot_data.build(folder, n, faults_on=False)
        version = WORK / "memory" / f"v1-{n}"
        contract = ["--contract", str(folder / "contract.yaml")]
        runs = [
            measure(
                DEMOCLI
                + [
                    "validate",
                    str(folder),
                    *contract,
                    "--no-cache",
                    "-j",
                    "2",
                    "-o",
                    str(version),
                    "--force",
                    "--report-format",
                    "json",
                ]
            )
            for _ in range(2)
        ]
        out["validate"][str(n)] = {
            "s": summary([r["s"] for r in runs]),
            "cpu_s": summary([r["cpu_s"] for r in runs]),
            "rss_mb": summary([r["rss_mb"] for r in runs]),
            "pss_mb": summary([r["pss_mb"] for r in runs]),
        }
        runs = [
            measure(
                DEMOCLI
                + [
                    "normalize",
                    str(version),
                    "--all-episodes",
                    "-o",
                    str(WORK / "memory" / f"v2-{n}"),
                    "--force",
                    "-j",
                    "2",
                    "--report-format",
                    "json",
                ]
            )
            for _ in range(2)
        ]
        out["normalize"][str(n)] = {
            "s": summary([r["s"] for r in runs]),
            "cpu_s": summary([r["cpu_s"] for r in runs]),
            "rss_mb": summary([r["rss_mb"] for r in runs]),
            "pss_mb": summary([r["pss_mb"] for r in runs]),
        }
        print(
            f"   {n} episodes: validate PSS {out['validate'][str(n)]['pss_mb']['max']:.0f} MB, normalize PSS "
            f"{out['normalize'][str(n)]['pss_mb']['max']:.0f} MB",
            flush=True,
        )
    lo, hi = (str(s) for s in MEMORY_SIZES[mode])
    for stage in ("validate", "normalize"):
        out[f"{stage} growth"] = out[stage][hi]["pss_mb"]["max"] / out[stage][lo]["pss_mb"]["max"]
    out["s"] = round(time.perf_counter() - t0, 1)
    out["cpu_s"] = round(children_cpu() - cpu0, 1)
    out["load"] = [load_before, list(os.getloadavg())]
    out["complete"] = True
    return out


# -- RESULTS.md -----------------------------------------------------------------------------------------


def _t(s: dict | None, unit: str = "s", digits: int = 2) -> str:
    if not s:
        return "–"
    unit = f" {unit}" if unit else ""
    if s["runs"] == 1:
        return f"{s['median']:.{digits}f}{unit}"
    return f"{s['median']:.{digits}f}{unit} ({s['min']:.{digits}f}–{s['max']:.{digits}f})"


def _target(ok: bool | None, text: str, cause: str) -> str:
    if ok is None:
        return f"- **not measured**: {text}. {cause}"
    return f"- **met**: {text}" if ok else f"- **not met**: {text}. Cause: {cause}"


def render(results: dict, info: dict) -> str:
    md = [
        "# Benchmark results",
        "",
        f"Last written by `python bench/run.py{' --quick' if info['mode'] == 'quick' else ''}` "
        f"(`make bench{'-quick' if info['mode'] == 'quick' else ''}`) on {info['date']} "
        f"({info['total_s'] / 60:.1f} minutes); every section shows the results on file in "
        "bench/results/, each from the last run of its script (`--only` reruns one), and says which "
        "sizes it covers. Every figure is the median of repeated runs with "
        "(min–max); ratios are taken between medians measured in the same run.",
        "",
        f"**Noise.** Load average {info['machine']['load_average'][0]:.1f} at the start of the run and "
        f"{info['end_load'][0]:.1f} at its end, for {info['machine']['cores']} cores (the benchmarks "
        "themselves keep it near 2)"
        + (
            ": **the run was under load** (over 1.0 a core), so its wall times are not this machine's quiet "
            "figures; prefer the CPU-time ratios"
            if loaded([info["machine"]["load_average"][0], info["end_load"][0]])
            else ""
        )
        + ". Anything else running on the machine inflates absolute times and "
        "widens the spread; the ratios are taken within one run, against a baseline that saw the same "
        "conditions, and each figure is given as wall and CPU time where the script measures both.",
        "",
        "## Machine and versions",
        "",
        f"- {info['machine']['cores']} cores, {info['machine']['ram_gb']} GB RAM, {info['machine']['cpu']}",
        f"- {info['machine']['os']}, Python {info['machine']['python']}",
    ]
    md += [f"- {k} {v}" for k, v in info["versions"].items()]
    md += [
        "",
        "Memory is sampled over the whole process tree (driver and workers): RSS every 20 ms, PSS every "
        "100 ms (reading PSS costs 0.65 ms a process; sampling it every 20 ms slowed a three-process run "
        "by ~10%). *RSS* sums each process's resident set, counting the shared libraries (numpy, pyarrow: "
        "~100 MB) once per process; *PSS* shares those pages out and is what the tree really occupies. "
        "The targets use PSS. PSS also divides shared pages with any other process mapping the same "
        "libraries, so it reads low while other Python processes run beside the benchmark.",
        "",
    ]
    md += _load_section(results)
    md += _peers_section(results.get("peers"))
    md += _memory_section(results.get("memory"))
    md += _ray_section(results.get("ray"))
    md += _validate_section(results.get("validate"))
    md += _startup_section(results.get("startup"))
    for name in ("dataset", "normalize", "dedup", "export", "readers", "report"):
        r = results.get(name)
        if r is None:
            continue
        md += [
            f"## {name}",
            "",
            f"`{r.get('command', '')}` — {'completed' if r.get('complete') else 'FAILED'} in "
            f"{r.get('s', 0):.0f} s{'; ' + r['error'] if r.get('error') else ''}. Its output:",
            "",
            "```",
            r.get("output", "").strip()[-6000:],
            "```",
            "",
        ]
    md += ["## Targets", ""] + _targets(results) + [""]
    return "\n".join(md)


def _load_section(results: dict) -> list[str]:
    """Each script's load, wall and CPU time: figures taken under load are marked as such."""
    md = [
        "## Load while each script ran",
        "",
        "1-minute load average at each script's start and end, against the cores. A script marked "
        "**under load** started or ended with more than one runnable task a core: its wall times (and "
        "wall-time ratios) include waiting for a core and are not the machine's quiet figures; its CPU "
        "times and CPU-time ratios hold up better, though caches shared with other work still skew them.",
        "",
        "| script | mode | CPU | load start → end | wall s | CPU s | under load |",
        "|---|---|---|---|---|---|---|",
    ]
    cores = os.cpu_count() or 1
    for name, r in results.items():
        load = r.get("load")
        if not load:
            md.append(f"| {name} | {r.get('mode', '–')} | – | not recorded | {r.get('s', 0):.0f} | – | unknown |")
            continue
        start, end = load[0][0], load[1][0]
        md.append(
            f"| {name} | {r.get('mode')} | {r.get('cpu', '–')} | {start:.1f} → {end:.1f} ({cores} cores) | "
            f"{r.get('s', 0):.0f} | {r.get('cpu_s', 0):.0f} | {'**under load**' if loaded([start, end]) else 'no'} |"
        )
    return md + [""]


def _peers_section(r: dict | None) -> list[str]:
    if not r:
        return []
    md = ["## validate against lerobot-doctor and lerobot-lint", ""]
    if not r.get("complete"):
        md += [f"FAILED: {r.get('error') or 'exit ' + str(r.get('rc'))}; see bench/results/peers.txt", ""]
    figs = r.get("figures") or {}
    if r.get("note"):
        md += [f"Note: {r['note']}.", ""]
    if figs.get("peers_skipped"):
        md += [f"**Peers skipped**: {figs['peers_skipped']}", ""]
    md += [
        "LeRobot v3.0 datasets written by bench/lerobot_data.py: 14-D `observation.state` (dims 0–2 an "
        "end-effector position in metres), 7-D `action` in [-1, 1], no images, 30 fps, 300 frames per "
        "episode, 11 fault kinds injected (one episode per kind at 100 episodes, five at 2,000). "
        "*pyarrow* is a plain read of exactly what democli validate reads (every data file's feature "
        "and index columns, the episode metadata, each episode's arrays as numpy), run as its own "
        "process like the others. democli runs with the dataset's contract (ranges, quality "
        "thresholds); near duplicates are `democli dedup`'s job, timed separately.",
        "",
    ]
    import lerobot_data

    for v in figs.get("validate", []):
        n = v["episodes"]
        md += [
            f"### {n} episodes x 300 frames",
            "",
            "| tool | wall time s | CPU time s | peak PSS MB | peak RSS MB |",
            "|---|---|---|---|---|",
        ]
        for tool in v["times"]:
            md.append(
                f"| {tool} | {_t(v['times'][tool], '')} | {_t(v.get('cpu_s', {}).get(tool), '')} | "
                f"{_t(v.get('pss_mb', {}).get(tool), '', 0)} | {_t(v['rss_mb'][tool], '', 0)} |"
            )
        md += (
            [""]
            + [
                f"- {k}: **{x:.2f}x** wall"
                + (f", **{v['cpu_ratios'][k]:.2f}x** CPU" if k in v.get("cpu_ratios", {}) else "")
                for k, x in v["ratios"].items()
            ]
            + [""]
        )
        tools = list(v["found"])
        md += ["| fault kind (what was injected) | " + " | ".join(tools) + " |", "|---|" + "---|" * len(tools)]
        for kind, text in lerobot_data.KINDS.items():
            cells = []
            for tool in tools:
                got = v["found"][tool].get(kind, [])
                want = 1 if kind == "constant_dimension" else len(v["truth"].get(kind, []))
                cells.append("yes" if got and len(got) >= want else (f"{len(got)}/{want}" if got else "no"))
            md.append(f"| {kind} ({text}) | " + " | ".join(cells) + " |")
        md += ["", "Kinds found: " + "; ".join(f"{t} {len(k)}/11" for t, k in v["kinds_found"].items()), ""]
        for tool, note in v.get("notes", {}).items():
            md.append(f"- {tool}: {note}")
        md.append("")
    for nr in figs.get("normalize", []):
        md += [
            f"### normalize vs lerobot recompute_stats, {nr['episodes']} episodes (no faults)",
            "",
            "| tool | wall time s | peak PSS MB | worst quantile error (abs; share of the range) |",
            "|---|---|---|---|",
        ]
        errs = nr.get("quantile_error", {})
        for tool in nr["times"]:
            key = "democli" if tool == "democli" else "lerobot"
            e = errs.get(key, {})
            text = "; ".join(
                f"{f}: {x['max_abs']:.2g} ({100 * x['max_rel_range']:.2g}%)"
                + (
                    ", within the stated bound"
                    if x.get("within_bound")
                    else (", OUTSIDE the stated bound" if "within_bound" in x else "")
                )
                for f, x in e.items()
            )
            md.append(
                f"| {tool} | {_t(nr['times'][tool], '')} | {_t(nr.get('pss_mb', {}).get(tool), '', 0)} | {text} |"
            )
        md += [
            "",
            f"- {nr.get('notes', '')}",
            "- democli's bound (docs/normalize.md): within one histogram bin "
            "width of the interval between the two order statistics numpy interpolates between.",
            "",
        ]
    return md


def _memory_section(r: dict | None) -> list[str]:
    if not r or not r.get("complete"):
        return []
    lo, hi = (str(s) for s in r["sizes"])
    md = [
        "## Memory flatness",
        "",
        f"Peak memory of `validate -o` and `normalize --all-episodes -o` (-j 2) on "
        f"LeRobot data without faults at {lo} and {hi} episodes (two runs each).",
        "",
        "| stage | episodes | wall time s | peak PSS MB | peak RSS MB |",
        "|---|---|---|---|---|",
    ]
    for stage in ("validate", "normalize"):
        for n in (lo, hi):
            x = r[stage][n]
            md.append(f"| {stage} | {n} | {_t(x['s'], '')} | {_t(x['pss_mb'], '', 0)} | {_t(x['rss_mb'], '', 0)} |")
    md += [
        "",
        f"Growth {lo} → {hi} episodes (peak PSS): validate {r['validate growth']:.2f}x, normalize "
        f"{r['normalize growth']:.2f}x.",
        "",
    ]
    return md


def _ray_section(r: dict | None) -> list[str]:
    if not r:
        return []
    f = r.get("figures") or {}
    if f.get("skipped"):
        return ["## Ray", "", f"Skipped: {f['skipped']}", ""]
    if "times" not in f:
        return ["## Ray", "", "FAILED: see bench/results/ray.txt", ""]
    md = [
        "## Ray against the local pool",
        "",
        f"`democli validate -j 2` on {f['episodes']} LeRobot episodes (300 frames), cache off, as subprocesses.",
        "",
        f"- local pool: {_t(f['times']['local'])}; Ray local mode: {_t(f['times']['ray'])}; "
        f"**ratio {f['ratio ray / local']:.2f}x** (Ray starts a GCS, a raylet and its workers per run: on "
        f"one machine it only costs; it pays off across nodes). Reports identical: {f['identical_reports']}.",
    ]
    tn = f.get("two_nodes")
    if tn and "nodes" in tn:
        md.append(
            f"- two Ray nodes on loopback (separate `ray start` processes, one CPU each): {tn['s']:.1f} s "
            f"including the driver's connection; episodes per node {tn['nodes']}; report identical to "
            f"the local one: {tn['identical_to_local']}."
        )
    return md + [""]


def _validate_section(r: dict | None) -> list[str]:
    if not r:
        return []
    md = [
        "## validate on synthetic HDF5 against an h5py loop",
        "",
        f"`{r.get('command', '')}`: synthetic "
        "episodes with two 96x96 cameras; the baseline reads exactly the arrays validate reads.",
        "",
    ]
    for v in r.get("figures") or []:
        md += [f"### {v['episodes']} episodes", "", "| run | wall s | CPU s | peak RSS MB |", "|---|---|---|---|"]
        for k, vals in v["times"].items():
            rss = v["rss_mb"].get(k)
            cpu = v.get("cpu_s", {}).get(k)
            md.append(
                f"| {k} | {_t(summary(vals), '')} | {_t(summary(cpu), '') if cpu else '–'} | "
                f"{_t(summary(rss), '', 0) if rss else '–'} |"
            )
        md += (
            [""]
            + [
                f"- {k}: **{x:.2f}x** wall"
                + (f", **{v['cpu_ratios'][k]:.2f}x** CPU" if k in v.get("cpu_ratios", {}) else "")
                for k, x in v["ratios"].items()
            ]
            + [""]
        )
    if not r.get("figures"):
        md += ["```", r.get("output", "").strip()[-4000:], "```", ""]
    return md


def _startup_section(r: dict | None) -> list[str]:
    f = (r or {}).get("figures")
    if not f:
        return []
    md = [
        "## Worker start-up",
        "",
        f"`democli validate` on {f['episodes']} synthetic episodes, started like the "
        "installed entry point, -j 0, 1 and 2 interleaved"
        + (" (**under load**: compare the CPU times)" if f.get("under_load") else "")
        + ".",
        "",
        "| run | wall s | CPU s | load |",
        "|---|---|---|---|",
    ]
    for key, x in f["runs"].items():
        md.append(f"| {key} | {x['s']:.2f} | {x['cpu_s']:.2f} | {x['load'][0]:.1f}–{x['load'][1]:.1f} |")
    for tree in ("this", "against"):
        if tree in f:
            t = f[tree]
            md.append(
                f"\n- {tree}: one worker's start-up (CPU of -j 1 less -j 0) {t['worker start-up cpu_s']:.2f} s; "
                f"-j 2 / -j 0 {t['j2 / j0 wall']:.2f}x wall, {t['j2 / j0 cpu']:.2f}x CPU"
            )
    return md + [""]


def _targets(results: dict) -> list[str]:
    out = []
    peers = (results.get("peers") or {}).get("figures") or {}
    big = max(peers.get("validate", []), key=lambda v: v["episodes"], default=None)
    if big:
        n = big["episodes"]
        ratio = big["ratios"]["democli / pyarrow"]
        bulk = big["ratios"].get("democli / pyarrow-bulk")
        bulk_text = f" ({bulk:.1f}x a bulk decode of the same columns)" if bulk else ""
        out.append(
            _target(
                ratio <= 2.0,
                f"democli validate within 2x of the plain pyarrow read at {n} x 300: {ratio:.1f}x{bulk_text}",
                "the read is a fraction of democli's time. Profile of the 2026-12-23 round (one "
                "process, 2,000 episodes): about 3 ms an episode, of which the rules about 1.5 ms "
                "(numpy calls per key on 300-frame arrays: Q101 jerk, T107 idle and V103 the largest), "
                "opening the episode and converting its columns most of the rest; each spawned worker "
                "costs 0.35-0.45 CPU s of imports; the driver receives and folds each result. Since "
                "the last run: a data file's episodes dealt in runs of one decoded window (two "
                "workers no longer decode the same row groups), T111's merge no longer quadratic. "
                "Next: the rules over a batch of episodes at once, with bit-identical results",
            )
        )
        pss = big.get("pss_mb", {}).get("democli", {}).get("max")
        out.append(
            _target(
                None if pss is None else pss < 300,
                f"democli validate peak memory under 300 MB at "
                f"{n} x 300: PSS {pss or 0:.0f} MB, RSS {big['rss_mb']['democli']['max']:.0f} MB",
                "three processes (driver and two workers) each load numpy, pyarrow and h5py "
                "(about 75 MB resident each before any data), each worker holds the row groups of "
                "its episode (a whole data file when the file is one row group, as lerobot's own "
                "writer makes it) and the driver reads the first data file whole for the "
                "F204/F205 facts",
            )
        )
        kinds = big["kinds_found"].get("democli", [])
        out.append(
            _target(
                len(kinds) == 11, f"democli finds every injected fault kind: {len(kinds)}/11", "see the table above"
            )
        )
        # The issue's speed-ups over the peers follow from the 2x target with the peers' times it
        # measured (doctor ~43 s, lint 320-400 s at 2,000 episodes); here they are stated as found.
        wanted = {"lerobot-doctor": 20, "lerobot-lint": 150}
        for peer in ("lerobot-doctor", "lerobot-lint"):
            if f"{peer} / democli" in big["ratios"]:
                x = big["ratios"][f"{peer} / democli"]
                peer_s = big["times"][peer]["median"]
                out.append(
                    _target(
                        x >= wanted[peer],
                        f"democli at least {wanted[peer]}x faster than {peer} at {n} "
                        f"episodes: {x:.1f}x ({peer} {peer_s:.1f} s, finding "
                        f"{len(big['kinds_found'].get(peer, []))}/11 kinds)",
                        f"democli is {big['ratios']['democli / pyarrow']:.1f}x the pyarrow read, not 2x "
                        f"(above), and {peer} took {peer_s:.0f} s here",
                    )
                )
        # lerobot-lint runs at the small size only (0.1-0.6 s an episode); it opens one dataset per
        # episode, so its time is linear in the episodes and can be carried to the large size.
        small = min(peers.get("validate", []), key=lambda v: v["episodes"])
        lint = small["times"].get("lerobot-lint")
        if lint and small["episodes"] < n and "lerobot-lint / democli" not in big["ratios"]:
            per = lint["median"] / small["episodes"]
            ours = big["times"]["democli"]["median"]
            out.append(
                _target(
                    per * n / ours >= 150,
                    f"democli at least 150x faster than lerobot-lint at {n} "
                    f"episodes: about {per * n / ours:.0f}x, an extrapolation (lint runs at "
                    f"{small['episodes']} episodes only: {per:.2f} s an episode, its start-up "
                    f"included, so on the high side; carried linearly to {n}: about {per * n:.0f} s "
                    f"against democli's measured {ours:.1f} s), finding "
                    f"{len(small['kinds_found'].get('lerobot-lint', []))}/11 kinds",
                    f"democli is {big['ratios']['democli / pyarrow']:.1f}x the pyarrow read, not 2x "
                    "(above); lint's own time is about what the issue measured (320-400 s)",
                )
            )
    elif results.get("peers"):
        out.append("- validate vs peers: no figures (see bench/results/peers.txt)")
    mem = results.get("memory")
    if mem and mem.get("complete"):
        for stage in ("validate", "normalize"):
            g = mem[f"{stage} growth"]
            out.append(
                _target(
                    g <= 1.10,
                    f"{stage} peak memory within 10% from {mem['sizes'][0]} to {mem['sizes'][1]} episodes: {g:.2f}x",
                    "what still grows is the driver: the episode "
                    "references and LeRobot metadata rows (~0.7 KB an episode), each episode's hash, "
                    "frames and bytes (~0.2 KB), the manifest entries while a version is written "
                    "(~0.4 KB); docs/scale.md",
                )
            )
    val = (results.get("validate") or {}).get("figures") or []
    if val:
        v = max(val, key=lambda v: v["episodes"])
        r = v["ratios"].get("j2 / baseline")
        out.append(
            _target(
                r is not None and r <= 1.5,
                f"validate -j 2 within 1.5x of the h5py loop at {v['episodes']} synthetic episodes: {r:.2f}x",
                "the h5py loop runs inside the benchmark's "
                "own process, reads no pixels and runs no rules; democli is a subprocess that pays "
                "about 0.6 s of start-up (interpreter, CLI, two spawned workers), which alone exceeds "
                "1.5x at 200 episodes, and per episode (~3.4 ms in one worker: -j 1 on 2,000 took 7.5 s) "
                "it indexes every link and dataset of the file, cameras included (HDF5 parses each "
                "file's metadata on first touch), and runs the rules",
            )
        )
        c = (v.get("cpu_ratios") or {}).get("j0 / baseline-sampled")
        if c is not None:
            out.append(
                _target(
                    c <= 1.3,
                    f"canonical validate -j 0 at most 1.3x the CPU time of the h5py loop reading what it reads "
                    f"(the sampled camera frames included) at {v['episodes']} synthetic episodes: {c:.2f}x",
                    "per episode the rules, the sampled frames' luminance and the index of every dataset's "
                    "creation properties on top of the reads; democli's start-up on top of that (RESULTS.md, "
                    "Speed round 2)",
                )
            )
    ds = (results.get("dataset") or {}).get("figures")
    if ds:
        stages = ds["runs"][0]["stages"]
        top = sorted(stages, key=lambda n: -stages[n]["cpu_s"])[:4]
        out.append(
            _target(
                ds["wall_s"] <= 40,
                f"`make dataset` on the embedded default at most 40 s after the venv exists: {ds['wall_s']:.0f} s wall, "
                f"{ds['cpu_s']:.0f} s CPU" + (" (under load)" if ds.get("under_load") else ""),
                "the stages run one after another, most of them on small work where the workers' "
                "start-up shows; by CPU time the largest are "
                + ", ".join(f"{n} {stages[n]['cpu_s']:.1f} s" for n in top)
                + " (the dataset section above has every stage)",
            )
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="the small sizes only (make bench-quick)")
    ap.add_argument(
        "--only",
        nargs="+",
        default=None,
        help="run only these (names: "
        + ", ".join([*SCRIPTS, "memory", "report"])
        + "); RESULTS.md still shows every result on file",
    )
    ap.add_argument("--resume", action="store_true", help="keep results already complete in this mode")
    ap.add_argument("--render", action="store_true", help="only rewrite RESULTS.md from bench/results/")
    args = ap.parse_args()
    if args.render:
        args.only = []
    mode = "quick" if args.quick else "full"
    RESULTS.mkdir(parents=True, exist_ok=True)
    WORK.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    info = {
        "mode": mode,
        "date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"),
        "machine": machine(),
        "versions": versions(),
    }
    names = [*SCRIPTS, "memory"] + (["report"] if (BENCH / "report.py").is_file() else [])
    results = {}
    for name in names:
        path = RESULTS / f"{name}.json"
        previous = json.loads(path.read_text()) if path.is_file() else None
        wanted = args.only is None or name in args.only
        if not wanted or (args.resume and previous and previous.get("complete") and previous.get("mode") == mode):
            if previous:
                results[name] = previous
            continue
        if name == "memory":
            print("\n== memory flatness", flush=True)
            try:
                r = memory_flatness(mode)
            except Exception as exc:  # one failed benchmark must not lose the others' figures
                r = {"name": "memory", "mode": mode, "complete": False, "error": f"{type(exc).__name__}: {exc}"}
        elif name == "report":
            SCRIPTS["report"] = ([], ["--episodes", "200"], False, 600)  # report.py has no --quick
            r = run_script(name, mode)
        else:
            r = run_script(name, mode)
        path.write_text(json.dumps(r, indent=2, sort_keys=True, default=str) + "\n")
        results[name] = r
    info["total_s"] = time.perf_counter() - start
    info["end_load"] = list(os.getloadavg())
    run_file = RESULTS / "run.json"
    if args.render and run_file.is_file():
        info = json.loads(run_file.read_text())  # the machine and load of the run that measured
    else:
        run_file.write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    (BENCH / "RESULTS.md").write_text(render(results, info) + "\n")
    print(f"\nwrote bench/RESULTS.md ({info['total_s'] / 60:.1f} min)")
    failed = [n for n, r in results.items() if not r.get("complete")]
    if failed:
        print(f"incomplete: {', '.join(failed)} (see bench/results/<name>.txt)")


if __name__ == "__main__":
    main()
