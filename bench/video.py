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

Both sides run as fresh processes, best of ``--repeat``; nothing is written outside a temporary
folder. Each run's CPU seconds (user + system of the process and its workers) are reported
beside its wall time, with the same ratios on CPU time: on a shared, loaded machine wall time
is mostly the share of the cores a run got, CPU time the work it did. ``--baseline REF``
measures the same commands with the sources of git revision REF too (``git archive`` into the
temporary folder), alternating the two trees run by run so a change in the machine's load
weighs on both; the output then holds both sets of figures and the load average and CPU model
of the run.

    PYTHONPATH=src python bench/video.py [--repeat 3] [--baseline REF]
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
                ["git", "-C", str(ROOT), "archive", args.baseline, "src"], capture_output=True, check=True
            ).stdout
            subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
            trees["baseline"] = base / "src"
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
