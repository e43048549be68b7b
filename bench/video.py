"""Camera checks at decoder speed, on the real AV1 sample (lerobot/dobot_cr5_v21, 10 videos,
2,280 frames of 480x640, 228 s of video).

- ``--deep`` (every frame decoded and checked by the C rules) against ``ffmpeg -threads T -i
  FILE -f null -`` decoding the same files one after another with the same thread count T
  (democli: one worker, ``formats.video.DECODE_THREADS`` decoder threads). Ratio = ffmpeg's
  time / democli's time, i.e. democli's throughput as a share of the decoder's; target >= 0.8.
- The default level (container index plus a sample of decoded frames) against real time:
  ratio = seconds of video / seconds of checking; target >= 50.
- LeRobot -> LeRobot export with ``--video`` by stream copy against the same export forced to
  re-encode (``--codec h264`` over the AV1 source); target >= 20.

- ``--memory``: peak resident memory of ``--deep`` on one episode of the sample (197 frames)
  and on the same episode made 10x longer (its frames played 10 times, 1,970 frames, the
  parquet tiled to match), both re-encoded the same way (h264, PyAV) in the temporary folder;
  the largest process of the run (driver or worker). Frames are streamed, so the ratio should
  stay near 1.

Both sides run as fresh processes, best of ``--repeat``; nothing is written outside a temporary
folder. Each source tree is copied there and byte-compiled first (``compileall``), so no run
pays for compiling its modules, whatever ``PYTHONDONTWRITEBYTECODE`` says. Each run's CPU
seconds (user + system of the process and its workers) are reported beside its wall time,
with the same ratios on CPU time: on a shared, loaded machine wall time
is mostly the share of the cores a run got, CPU time the work it did. ``--baseline REF``
measures the same commands with the sources of git revision REF too (``git archive`` into the
temporary folder), alternating the two trees run by run so a change in the machine's load
weighs on both; the output then holds both sets of figures and the load average and CPU model
of the run.

    PYTHONPATH=src python bench/video.py [--repeat 3] [--baseline REF] [--memory]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data" / "lerobot" / "dobot_cr5_v21"
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "tests"))


CPU: dict[float, float] = {}  # wall seconds of a run -> its CPU seconds (user + system, all its processes)


def run(cmd: list[str], ok=(0, 1), src: Path = ROOT / "src") -> float:
    """Wall seconds of one fresh process (its CPU seconds, children included, kept in ``CPU``)."""
    import resource

    env = {**os.environ, "PYTHONPATH": str(src)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    elapsed = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode not in ok:
        raise SystemExit(f"{' '.join(cmd)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    CPU[elapsed] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return elapsed


def peak_rss_mb(cmd: list[str], src: Path) -> float:
    """Largest resident set (MiB) of any process of one fresh run of ``cmd`` (driver, workers)."""
    probe = (
        "import resource, subprocess, sys; "
        "rc = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode; "
        "print(rc, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    env = {**os.environ, "PYTHONPATH": str(src)}
    out = subprocess.run([sys.executable, "-c", probe, *cmd], capture_output=True, text=True, env=env, check=True)
    rc, kb = out.stdout.split()
    if int(rc) not in (0, 1):
        raise SystemExit(f"{' '.join(cmd)} exited {rc}")
    return int(kb) / 1024


def long_episode(tmp: Path, times: int) -> Path:
    """Episode 0 of the sample with its frames played ``times`` times over (h264, 10 Hz) and its
    parquet tiled to match, in ``tmp``; ``times=1`` is the episode re-encoded the same way."""
    from fractions import Fraction

    import av
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq
    from camera_samples import DATA, FPS, VIDEO, dobot_copy

    folder = dobot_copy(tmp, (0,))
    video, data = folder / VIDEO.format(0), folder / DATA.format(0)
    with av.open(str(video)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]
    with av.open(str(video.with_suffix(".tmp.mp4")), "w") as c:
        s = c.add_stream("libx264", rate=FPS, options={"preset": "ultrafast", "crf": "18", "g": "10"})
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        s.time_base = Fraction(1, FPS)
        for k in range(times * len(frames)):
            vf = av.VideoFrame.from_ndarray(frames[k % len(frames)], format="rgb24")
            vf.pts, vf.time_base = k, Fraction(1, FPS)
            for packet in s.encode(vf):
                c.mux(packet)
        for packet in s.encode():
            c.mux(packet)
    video.with_suffix(".tmp.mp4").replace(video)
    table = pq.read_table(data)
    table = pa.concat_tables([table] * times)
    n = table.num_rows
    for name, values in (
        ("timestamp", pa.array((np.arange(n) / FPS).astype(np.float32))),
        ("frame_index", pa.array(np.arange(n, dtype=np.int64))),
        ("index", pa.array(np.arange(n, dtype=np.int64))),
    ):
        table = table.set_column(table.column_names.index(name), name, values)
    pq.write_table(table, data)
    episodes = folder / "meta" / "episodes.jsonl"
    rows = [json.loads(line) for line in episodes.read_text().splitlines() if line.strip()]
    for row in rows:
        if row["episode_index"] == 0:
            row["length"] = n
    episodes.write_text("".join(json.dumps(r) + "\n" for r in rows))
    meta = json.loads((folder / "meta" / "info.json").read_text())
    meta.update(total_episodes=1, total_frames=n, total_videos=1)
    (folder / "meta" / "info.json").write_text(json.dumps(meta, indent=4))
    return folder


def best(cmd: list[str], repeat: int, ok=(0, 1)) -> float:
    return min(run(cmd, ok) for _ in range(repeat))


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} x {os.cpu_count()}"
    except OSError:
        pass
    import platform

    return f"{platform.processor() or platform.machine()} x {os.cpu_count()}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline", metavar="REF", help="also measure the sources of this git revision")
    ap.add_argument("--memory", action="store_true", help="also measure --deep's peak memory, short vs 10x long")
    args = ap.parse_args()
    load_start = os.getloadavg()
    if not DATA.is_dir():
        raise SystemExit(f"{DATA} is not here")
    if shutil.which("ffmpeg") is None:
        raise SystemExit("ffmpeg is not installed (apt-get install -y ffmpeg)")
    from democli.formats.video import DECODE_THREADS, read_index
    from democli.infer import infer_contract

    videos = sorted(DATA.rglob("*.mp4"))
    seconds = sum(len(read_index(v).times) * read_index(v).frame_s for v in videos)
    frames = sum(len(read_index(v).times) for v in videos)
    democli = [sys.executable, "-m", "democli"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        trees = {"current": ROOT / "src"}
        if args.baseline:
            base = tmp / "baseline"
            base.mkdir()
            archive = subprocess.run(
                ["git", "-C", str(ROOT), "archive", args.baseline, "src", "contracts"], capture_output=True, check=True
            ).stdout
            subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
            trees["baseline"] = base / "src"
        for name in list(trees):  # each tree copied and byte-compiled alike: no run pays for compiling
            copy = tmp / f"tree-{name}" / "src"
            shutil.copytree(trees[name], copy, ignore=shutil.ignore_patterns("__pycache__"))
            subprocess.run([sys.executable, "-m", "compileall", "-q", str(copy)], check=True)
            trees[name] = copy
        contract = tmp / "c.yaml"
        contract.write_text(infer_contract(DATA).text)
        check = democli + [
            "validate",
            str(DATA),
            "--contract",
            str(contract),
            "--select",
            "C",
            "--workers",
            "1",
            "--no-cache",
            "--report-format",
            "json",
        ]
        ffmpeg = best(
            [
                "bash",
                "-c",
                " && ".join(
                    f"ffmpeg -nostdin -loglevel error -threads {DECODE_THREADS} -i {v} -f null -" for v in videos
                ),
            ],
            args.repeat,
            ok=(0,),
        )

        def alternate(make, repeat: int) -> dict[str, float]:
            """Best of ``repeat`` per tree, the trees taking turns."""
            times: dict[str, list[float]] = {name: [] for name in trees}
            for i in range(repeat):
                for name, src in trees.items():
                    times[name].append(make(name, src, i))
            return {name: (min(ts), min(CPU[t] for t in ts)) for name, ts in times.items()}

        deep = alternate(lambda _n, src, _i: run(check + ["--deep"], src=src), args.repeat)
        default = alternate(lambda _n, src, _i: run(check, src=src), args.repeat)

        # export: the ten episodes put on the 10 Hz clock (camera_samples.dobot_copy)
        import pytest  # noqa: F401  (camera_samples imports conftest, which imports pytest)
        from camera_samples import contract_for, dobot_copy

        folder = dobot_copy(tmp, range(10))
        c2 = contract_for(folder, tmp)
        env_cmds = [
            democli + ["validate", str(folder), "--contract", str(c2), "-o", str(tmp / "v1")],
            democli + ["split", str(tmp / "v1"), "-o", str(tmp / "v2"), "--ratios", "train=1,val=0,test=0"],
            democli + ["normalize", str(tmp / "v2"), "-o", str(tmp / "v3")],
        ]
        for cmd in env_cmds:
            run(cmd, ok=(0,))

        def export(codec: str):
            def one(name: str, src: Path, i: int) -> float:
                out = tmp / f"e-{name}-{codec}-{i}"
                cmd = democli + [
                    "export",
                    str(tmp / "v3"),
                    "--to",
                    "lerobot",
                    "--video",
                    "--codec",
                    codec,
                    "-o",
                    str(out),
                ]
                return run(cmd, ok=(0,), src=src)

            return one

        copy = alternate(export("libsvtav1"), args.repeat)
        reencode = alternate(export("h264"), max(1, args.repeat - 1))
        memory: dict[str, dict[str, float]] = {}
        if args.memory:
            folders = {}
            for times in (1, 10):
                (tmp / f"m{times}").mkdir()
                folder = long_episode(tmp / f"m{times}", times)
                folders[times] = (folder, contract_for(folder, tmp / f"m{times}"))
            for name, src in trees.items():
                peaks = {
                    times: min(
                        peak_rss_mb(
                            democli
                            + ["validate", str(f), "--contract", str(c), "--select", "C", "--deep", "--workers", "1"]
                            + ["--no-cache", "--report-format", "json"],
                            src,
                        )
                        for _ in range(max(1, args.repeat - 1))
                    )
                    for times, (f, c) in folders.items()
                }
                memory[name] = {
                    "deep_peak_rss_mb_197_frames": round(peaks[1], 1),
                    "deep_peak_rss_mb_1970_frames": round(peaks[10], 1),
                    "deep_peak_rss_long_vs_short": round(peaks[10] / peaks[1], 2),
                }
    cpu_ffmpeg = CPU[ffmpeg]
    figures = {
        name: {
            "deep_s": round(deep[name][0], 2),
            "deep_vs_ffmpeg": round(ffmpeg / deep[name][0], 2),
            "default_s": round(default[name][0], 2),
            "default_x_realtime": round(seconds / default[name][0], 1),
            "export_copy_s": round(copy[name][0], 2),
            "export_reencode_h264_s": round(reencode[name][0], 2),
            "copy_speedup": round(reencode[name][0] / copy[name][0], 1),
            "cpu_s": {
                "deep": round(deep[name][1], 2),
                "default": round(default[name][1], 2),
                "export_copy": round(copy[name][1], 2),
                "export_reencode_h264": round(reencode[name][1], 2),
            },
            "cpu_ratios": {
                "deep_vs_ffmpeg": round(cpu_ffmpeg / deep[name][1], 2),
                "default_x_realtime": round(seconds / default[name][1], 1),
                "copy_speedup": round(reencode[name][1] / copy[name][1], 1),
            },
            **memory.get(name, {}),
        }
        for name in trees
    }
    result = {
        "videos": len(videos),
        "frames": frames,
        "video_seconds": round(seconds, 1),
        "decoder_threads": DECODE_THREADS,
        "ffmpeg_decode_s": round(ffmpeg, 2),
        "ffmpeg_decode_cpu_s": round(cpu_ffmpeg, 2),
        **figures["current"],
        **({"baseline": {"revision": args.baseline, **figures["baseline"]}} if args.baseline else {}),
        "load_average_start": [round(x, 2) for x in load_start],
        "load_average_end": [round(x, 2) for x in os.getloadavg()],
        "cpu": cpu_model(),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
