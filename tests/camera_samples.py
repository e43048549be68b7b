"""Camera faults injected into the real AV1 sample by re-encoding its video with PyAV.

``dobot_copy`` copies some episodes of ``lerobot/dobot_cr5_v21`` (meta, parquet, videos) into
a temporary folder and puts their parquet ``timestamp`` on the 10 Hz clock the videos are
presented at (the sample's own capture times are 0.03-2 s off its frames: C102 on every
episode, as lerobot would raise). ``reencode`` rewrites one episode's video from its decoded
frames through an edit (frames duplicated, blacked out, dropped, or presentation times shifted).
"""

from __future__ import annotations

import json
import shutil
from fractions import Fraction
from pathlib import Path

import numpy as np

from conftest import shared_data

DOBOT = "lerobot/dobot_cr5_v21"
FPS = 10
VIDEO = "videos/chunk-000/observation.images.top/episode_{:06d}.mp4"
DATA = "data/chunk-000/episode_{:06d}.parquet"
KEY = "observations/images.top"


def dobot_copy(tmp_path: Path, episodes=(0,)) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    src = shared_data(DOBOT)
    out = tmp_path / "dobot"
    shutil.copytree(src / "meta", out / "meta")
    for i in episodes:
        for rel in (DATA.format(i), VIDEO.format(i)):
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src / rel, out / rel)
        table = pq.read_table(out / DATA.format(i))
        ts = pa.array((np.arange(table.num_rows) / FPS).astype(np.float32))
        pq.write_table(table.set_column(table.column_names.index("timestamp"), "timestamp", ts), out / DATA.format(i))
    for p in out.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    return out


def contract_for(folder: Path, tmp_path: Path) -> Path:
    from democli.infer import infer_contract

    path = tmp_path / "contract.yaml"
    path.write_text(infer_contract(folder).text)
    return path


def decoded(video: Path) -> list[np.ndarray]:
    import av

    with av.open(str(video)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]


def reencode(video: Path, edit=None, *, shift_s: float = 0.0, shift_from: int = 0) -> None:
    """Rewrite ``video`` (h264) from its own frames passed through ``edit(list) -> list``, frame
    ``k`` presented at ``k / FPS``, plus ``shift_s`` from frame ``shift_from`` on (MP4 muxers
    move a stream's first frame to time 0, so a shift shows only after the start)."""
    import av

    frames = decoded(video)
    if edit is not None:
        frames = edit(frames)
    tmp = video.with_suffix(".tmp.mp4")
    with av.open(str(tmp), "w") as c:
        s = c.add_stream("libx264", rate=FPS, options={"preset": "ultrafast", "crf": "18", "g": "10"})
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        s.time_base = s.codec_context.time_base = Fraction(1, 1000)  # keep the shift, not 1/FPS ticks
        for k, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts = int(round((k / FPS + (shift_s if k >= shift_from else 0.0)) * 1000))
            vf.time_base = Fraction(1, 1000)
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    tmp.replace(video)


def validate_cameras(folder: Path, contract: Path, deep: bool) -> dict:
    from democli.pipeline import RunOptions
    from democli.pipeline.validate import validate

    return validate(
        folder, contract=contract, select=("C",), deep=deep, run=RunOptions(workers=1, cache_dir=None)
    ).report


def case(
    tmp_path: Path, edit=None, *, shift_s: float = 0.0, shift_from: int = 0, deep: bool = False, episode: int = 0
) -> dict:
    folder = dobot_copy(tmp_path, (episode,))
    contract = contract_for(folder, tmp_path)
    reencode(folder / VIDEO.format(episode), edit, shift_s=shift_s, shift_from=shift_from)
    return validate_cameras(folder, contract, deep)


def rows(episode: int = 0) -> int:
    import pyarrow.parquet as pq

    return pq.read_metadata(shared_data(DOBOT) / DATA.format(episode)).num_rows


def info(folder: Path) -> dict:
    return json.loads((folder / "meta" / "info.json").read_text())


def validate_format(folder: Path, contract: Path) -> dict:
    from democli.pipeline import RunOptions
    from democli.pipeline.validate import validate

    return validate(folder, contract=contract, select=("F2",), run=RunOptions(workers=1, cache_dir=None)).report


def format_case(tmp_path: Path, edit) -> dict:
    """The whole real v2.1 sample copied (quiet on every F2 rule), ``edit(folder)`` applied."""
    folder = dobot_copy(tmp_path, range(10))
    contract = contract_for(folder, tmp_path)
    edit(folder)
    return validate_format(folder, contract)
