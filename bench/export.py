"""Export throughput against each format's own writer, measured in the same run.

    python bench/export.py [--episodes 40] [--work DIR]
        [--lerobot-python .venv-interop/lerobot/bin/python] [--rlds-python .venv-interop/rlds/bin/python]

Builds a synthetic version (two 96x96 cameras; validate, split, normalize), then times:
  democli lerobot          democli export --to lerobot (PNG images), frames/s
  democli lerobot --video  the same with AV1 video
  lerobot writer           LeRobotDataset.create / add_frame / save_episode / finalize on the same
                           frames, in the lerobot venv (images, then video)
  democli rlds             democli export --to rlds, steps/s
  tfds builder             a GeneratorBasedBuilder yielding the same episodes, download_and_prepare,
                           in the rlds venv
Prints each rate and democli's ratio to the baseline, by wall clock and by CPU time (democli's: user +
sys of the process and its workers; a baseline's: its process's CPU time while it writes), and
democli's LeRobot export at -j 1 against -j 2. A baseline whose venv is missing is skipped (make
interop-venvs makes them). Targets: lerobot >= 8x, rlds >= 2x, -j 2 >= 1.8x -j 1. On a shared
machine the CPU ratios are the ones to read (the load is printed before and after).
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
DEMOCLI = [sys.executable, "-m", "democli"]

LEROBOT_WRITER = r"""
import sys, time, numpy as np
from democli.exporters.check import SourceEpisodes
from lerobot.datasets.lerobot_dataset import LeRobotDataset
src = SourceEpisodes(sys.argv[1]); video = sys.argv[3] == "video"
lay = src.layout
feats = {"observation.state": {"dtype": "float32", "shape": (lay.state_dim,), "names": lay.state_names},
         "action": {"dtype": "float32", "shape": (lay.action_dim,), "names": lay.action_names}}
for cam in lay.cameras:
    feats[f"observation.images.{cam}"] = {"dtype": "video" if video else "image", "shape": lay.image_shapes[cam],
                                         "names": ["height", "width", "channels"]}
eps = [(src.frames(i), src.images(i)) for i in sorted(src.refs)]   # read before the clock starts
t, c = time.perf_counter(), time.process_time()
ds = LeRobotDataset.create("bench/lerobot", fps=int(lay.hz), features=feats, root=sys.argv[2], use_videos=video)
n = 0
for fr, pix in eps:
    for i in range(fr.frames):
        frame = {"observation.state": fr.state[i], "action": fr.action[i], "task": fr.task}
        for cam in lay.cameras:
            frame[f"observation.images.{cam}"] = pix[cam][i]
        ds.add_frame(frame)
        n += 1
    ds.save_episode()
ds.finalize()
print("RESULT", n, time.perf_counter() - t, time.process_time() - c)
"""

TFDS_BUILDER = r"""
import sys, time, numpy as np, tensorflow_datasets as tfds
from democli.exporters.check import SourceEpisodes
src = SourceEpisodes(sys.argv[1])
lay = src.layout
ids = sorted(src.refs)
eps = {i: (src.frames(i), src.images(i)) for i in ids}   # read before the clock starts

class BenchSet(tfds.core.GeneratorBasedBuilder):
    VERSION = tfds.core.Version("1.0.0")
    def _info(self):
        obs = {"state": tfds.features.Tensor(shape=(lay.state_dim,), dtype=np.float32)}
        for cam in lay.cameras:
            obs[cam] = tfds.features.Image(shape=lay.image_shapes[cam], encoding_format="png")
        return self.dataset_info_from_configs(features=tfds.features.FeaturesDict({"steps": tfds.features.Dataset({
            "observation": tfds.features.FeaturesDict(obs),
            "action": tfds.features.Tensor(shape=(lay.action_dim,), dtype=np.float32),
            "is_first": tfds.features.Scalar(dtype=np.bool_), "is_last": tfds.features.Scalar(dtype=np.bool_),
            "language_instruction": tfds.features.Text()})}))
    def _split_generators(self, dl):
        return {"train": self._generate_examples()}
    def _generate_examples(self):
        for i in ids:
            fr, pix = eps[i]
            yield i, {"steps": [{"observation": {"state": fr.state[t], **{c: pix[c][t] for c in lay.cameras}},
                                 "action": fr.action[t], "is_first": t == 0, "is_last": t == fr.frames - 1,
                                 "language_instruction": fr.task} for t in range(fr.frames)]}

t, c = time.perf_counter(), time.process_time()
BenchSet(data_dir=sys.argv[2]).download_and_prepare()
print("RESULT", sum(eps[i][0].frames for i in ids), time.perf_counter() - t, time.process_time() - c)
"""


def run(cmd, env=None) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})})


def _children_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def democli(args, env) -> float:
    return democli_timed(args, env)[0]


def democli_timed(args, env) -> tuple[float, float]:
    """(wall, CPU) seconds of one democli run, its workers' CPU included."""
    t, c = time.perf_counter(), _children_cpu()
    r = run(DEMOCLI + args, env)
    if r.returncode:
        raise SystemExit(r.stderr)
    return time.perf_counter() - t, _children_cpu() - c


def baseline(python: Path, script: str, args: list[str], workdir: Path) -> tuple[int, float, float] | None:
    if not python.is_file():
        print(f"  (skipped: {python} not found; make interop-venvs)")
        return None
    # tfds finds a builder's files through its module, so the script lives in a package folder.
    pkg = workdir / "benchpkg"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "job.py").write_text(script)
    r = run(
        [str(python), "-c", "import benchpkg.job", *args],
        {"PYTHONPATH": f"{workdir}:{ROOT / 'src'}", "HF_HUB_OFFLINE": "1", "TF_CPP_MIN_LOG_LEVEL": "3"},
    )
    line = [x for x in r.stdout.splitlines() if x.startswith("RESULT")]
    if not line:
        print("  baseline failed:", (r.stderr or r.stdout)[-800:])
        return None
    _, n, secs, cpu = line[-1].split()
    return int(n), float(secs), float(cpu)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--work", type=Path, default=None)
    p.add_argument("--lerobot-python", type=Path, default=ROOT / ".venv-interop/lerobot/bin/python")
    p.add_argument("--rlds-python", type=Path, default=ROOT / ".venv-interop/rlds/bin/python")
    p.add_argument("--quick", action="store_true", help="20 episodes")
    a = p.parse_args()
    if a.quick:
        a.episodes = 20
    work = a.work or Path(tempfile.mkdtemp(prefix="democli-bench-export-"))
    env = {"PYTHONPATH": str(ROOT / "src")}
    v = work / "v3"
    if not v.exists():
        for args in (
            ["synth", str(work / "raw"), "--episodes", str(a.episodes), "--faults", "none", "--workers", "2"],
            ["validate", str(work / "raw"), "-o", str(work / "v1"), "--workers", "2", "--report-file", "/dev/null"],
            ["split", str(work / "v1"), "-o", str(work / "v2"), "--workers", "2", "--report-file", "/dev/null"],
            ["normalize", str(work / "v2"), "-o", str(v), "--workers", "2", "--report-file", "/dev/null"],
        ):
            democli(args, env)
    frames = json.loads((v / "dataset.json").read_text())["episodes"]
    total = sum(e["frames"] for e in frames)
    print(f"{len(frames)} episodes, {total} frames, two 96x96 cameras; load {os.getloadavg()[0]:.2f}")
    results = {}

    def export_args(to: str, out: Path, workers: int, *extra: str) -> list[str]:
        shutil.rmtree(out, ignore_errors=True)
        return [
            "export",
            str(v),
            "--to",
            to,
            "-o",
            str(out),
            "--workers",
            str(workers),
            "--report-file",
            "/dev/null",
            *extra,
        ]

    for label, extra, mode in (("lerobot", [], "image"), ("lerobot --video", ["--video"], "video")):
        secs, cpu = democli_timed(export_args("lerobot", work / f"out-{mode}", 2, *extra), env)
        print(f"democli {label:16s} {total / secs:9.1f} frames/s wall {secs:7.2f} s  CPU {cpu:7.2f} s")
        ref_out = work / f"lerobot-{mode}"
        shutil.rmtree(ref_out, ignore_errors=True)
        b = baseline(a.lerobot_python, LEROBOT_WRITER, [str(v), str(ref_out), mode], work)
        if b:
            print(
                f"lerobot writer {mode:10s} {b[0] / b[1]:9.1f} frames/s wall {b[1]:7.2f} s  CPU {b[2]:7.2f} s   "
                f"democli/lerobot: wall {b[1] / secs:.2f}, CPU {b[2] / cpu:.2f}"
            )
            results[label] = round(b[1] / secs, 2)
            results[f"{label} (CPU)"] = round(b[2] / cpu, 2)
    one = democli_timed(export_args("lerobot", work / "out-j1", 1), env)
    two = democli_timed(export_args("lerobot", work / "out-j2", 2), env)
    print(
        f"democli lerobot -j 1 wall {one[0]:.2f} s CPU {one[1]:.2f} s; -j 2 wall {two[0]:.2f} s CPU {two[1]:.2f} s; "
        f"-j 2 / -j 1 wall {one[0] / two[0]:.2f}"
    )
    results["lerobot -j 2 / -j 1 (wall)"] = round(one[0] / two[0], 2)
    secs, cpu = democli_timed(export_args("rlds", work / "out-rlds", 2), env)
    print(f"democli rlds             {total / secs:9.1f} steps/s  wall {secs:7.2f} s  CPU {cpu:7.2f} s")
    ref_out = work / "tfds"
    shutil.rmtree(ref_out, ignore_errors=True)
    b = baseline(a.rlds_python, TFDS_BUILDER, [str(v), str(ref_out)], work)
    if b:
        print(
            f"tfds builder             {b[0] / b[1]:9.1f} steps/s  wall {b[1]:7.2f} s  CPU {b[2]:7.2f} s   "
            f"democli/tfds: wall {b[1] / secs:.2f}, CPU {b[2] / cpu:.2f}"
        )
        results["rlds"] = round(b[1] / secs, 2)
        results["rlds (CPU)"] = round(b[2] / cpu, 2)
    print(f"load {os.getloadavg()[0]:.2f}")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
