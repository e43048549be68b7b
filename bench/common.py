"""Shared by the bench scripts: run a command and sample its process tree, summarise repeats."""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parent.parent
DEMOCLI = [sys.executable, "-m", "democli"]
INTEROP_LEROBOT = ROOT / ".venv-interop" / "lerobot"


def env(extra: dict | None = None) -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT / "src"), **(extra or {})}


def measure(
    cmd: list[str], *, ok=(0, 1), environ: dict | None = None, cwd: Path | None = None, timeout: float = 3600
) -> dict:
    """Wall time (s), CPU time (s: user and system of the command and every process it waited
    for, its workers included), the 1-minute load average before and after, and peak RSS and peak
    PSS (MB, summed over the whole process tree; RSS sampled every 20 ms, PSS every 100 ms).
    Measured commands run one at a time, so the children's rusage delta is this command's."""
    load_before = os.getloadavg()[0]
    cpu_before = children_cpu()
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=environ or env(), cwd=cwd)
    peak = peak_pss = 0.0
    stop = threading.Event()

    def sample():
        # RSS summed over the tree counts the shared libraries of every worker again (numpy,
        # pyarrow: ~100 MB a process); PSS shares them out, so it is what the tree really holds.
        # The sampler must not slow what it measures: listing the tree (a /proc scan, 0.5 ms)
        # and PSS (smaps_rollup, 0.65 ms a process) every 20 ms took ~10% of a core, on two
        # cores enough to add 0.3 s to a 2.8 s democli run and far less to a one-process
        # baseline. So RSS (statm, 8 us) is read every 20 ms, PSS every 100 ms and the tree
        # every 200 ms; a process's peak lasts longer than that (its decoded data).
        nonlocal peak, peak_pss
        try:
            root = psutil.Process(proc.pid)
        except psutil.NoSuchProcess:
            return
        procs, tick = [root], 0
        while not stop.is_set():
            if tick % 10 == 0:
                try:
                    procs = [root] + root.children(recursive=True)
                except psutil.Error:
                    pass
            rss = pss = 0
            for p in procs:
                try:
                    rss += p.memory_info().rss
                    if tick % 5 == 0:
                        info = p.memory_full_info()
                        pss += getattr(info, "pss", info.rss)
                except psutil.Error:
                    pass
            peak = max(peak, rss / 2**20)
            if tick % 5 == 0:
                peak_pss = max(peak_pss, pss / 2**20)
            tick += 1
            time.sleep(0.02)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    elapsed = time.perf_counter() - start
    cpu = children_cpu() - cpu_before
    stop.set()
    t.join()
    if proc.returncode not in ok:
        raise RuntimeError(
            f"{' '.join(map(str, cmd[:4]))} ... failed ({proc.returncode}): {err.decode(errors='replace')[-2000:]}"
        )
    return {
        "s": elapsed,
        "cpu_s": cpu,
        "load": [load_before, os.getloadavg()[0]],
        "rss_mb": peak,
        "pss_mb": peak_pss,
        "rc": proc.returncode,
        "stdout": out,
        "stderr": err,
    }


def children_cpu() -> float:
    """User and system seconds of every child process waited for so far."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def loaded(loads: list[float]) -> bool:
    """Whether a 1-minute load average over 1.0 a core (at a start or an end) makes wall times
    untrustworthy: the command shared its cores with something else."""
    return max(loads) > (os.cpu_count() or 1)


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def summary(values: list[float]) -> dict:
    return {"min": min(values), "median": statistics.median(values), "max": max(values), "runs": len(values)}


def fmt(s: dict, unit: str = "s") -> str:
    return f"{s['median']:.2f} {unit} (min {s['min']:.2f}, max {s['max']:.2f}, n={s['runs']})"


def interleaved(baseline, democli, repeats: int, cpu: dict | None = None) -> tuple[list[float], list[float], list[int]]:
    """Alternate the in-process baseline and democli ``repeats`` times, so both see the same page
    cache and machine load: (baseline seconds, democli seconds, democli peak RSS bytes). With
    ``cpu`` (a dict), its "baseline" and "democli" lists receive each run's CPU seconds too."""
    base, ours, peaks = [], [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        baseline()
        base.append(time.perf_counter() - t)
        if cpu is not None:
            cpu.setdefault("baseline", []).append(time.process_time() - c)
            c = children_cpu()
        elapsed, peak = democli()
        if cpu is not None:
            cpu.setdefault("democli", []).append(children_cpu() - c)
        ours.append(elapsed)
        peaks.append(peak)
    return base, ours, peaks


def finish(results: dict, json_path: Path | None, work: Path, keep: bool) -> None:
    """Write the figures as JSON when asked, and drop a work folder nobody asked to keep."""
    import json
    import shutil

    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(results, indent=2, sort_keys=True, default=str) + "\n")
    if not keep:
        shutil.rmtree(work, ignore_errors=True)
