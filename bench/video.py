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
folder.

    PYTHONPATH=src python bench/video.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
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


def run(cmd: list[str], ok=(0, 1)) -> float:
    import os

    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    elapsed = time.perf_counter() - t
    if proc.returncode not in ok:
        raise SystemExit(f"{' '.join(cmd)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    return elapsed


def best(cmd: list[str], repeat: int, ok=(0, 1)) -> float:
    return min(run(cmd, ok) for _ in range(repeat))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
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
        deep = best(check + ["--deep"], args.repeat)
        default = best(check, args.repeat)

        # export: a version of two episodes put on the 10 Hz clock (camera_samples.dobot_copy)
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

        def export(codec: str, i: int) -> float:
            out = tmp / f"e-{codec}-{i}"
            return run(
                democli + ["export", str(tmp / "v3"), "--to", "lerobot", "--video", "--codec", codec, "-o", str(out)],
                ok=(0,),
            )

        copy = min(export("libsvtav1", i) for i in range(args.repeat))
        reencode = min(export("h264", i) for i in range(max(1, args.repeat - 1)))
    result = {
        "videos": len(videos),
        "frames": frames,
        "video_seconds": round(seconds, 1),
        "decoder_threads": DECODE_THREADS,
        "ffmpeg_decode_s": round(ffmpeg, 2),
        "deep_s": round(deep, 2),
        "deep_vs_ffmpeg": round(ffmpeg / deep, 2),
        "default_s": round(default, 2),
        "default_x_realtime": round(seconds / default, 1),
        "export_copy_s": round(copy, 2),
        "export_reencode_h264_s": round(reencode, 2),
        "copy_speedup": round(reencode / copy, 1),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
