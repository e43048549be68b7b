"""democli show: a contact sheet PNG of the expected size, an MP4 with one video frame per shown frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from democli.pipeline import RunOptions


@pytest.fixture(scope="module")
def version(tmp_path_factory):
    from democli.pipeline.validate import validate
    from democli.synth import synthesize

    base = tmp_path_factory.mktemp("show")
    synthesize(base / "raw", episodes=8, seed=3, faults="idle_pause=0.5", workers=1)
    validate(base / "raw", out=base / "v1", run=RunOptions(workers=0, cache_dir=None))
    return base / "v1"


def _idle_episode(version) -> tuple[str, dict]:
    report = json.loads((version / "reports" / "validate.json").read_text())
    finding = next(f for f in report["findings"] if f["code"] == "T107")
    return finding["episode"], finding


def test_png_contact_sheet(version, tmp_path):
    from PIL import Image

    from democli.pipeline.report import show
    from democli.visual.show import DPI, SHEET_IN

    episode, _ = _idle_episode(version)
    out = tmp_path / "ep.png"
    result = show(version, episode, out=out)
    assert result.out == out and result.frames > 0
    with Image.open(out) as im:
        im.load()
        assert im.size == (int(SHEET_IN[0] * DPI), int(SHEET_IN[1] * DPI))
        # the camera row is drawn: the contact sheet is not a blank canvas
        top = np.asarray(im.convert("RGB").crop((0, 0, im.width, im.height // 3))).reshape(-1, 3)
        assert len(np.unique(top, axis=0)) > 100


def test_mp4_has_one_frame_per_shown_frame(version, tmp_path):
    av = pytest.importorskip("av")
    from democli.pipeline.report import show
    from democli.visual.show import DPI, VIDEO_IN

    episode, _ = _idle_episode(version)
    out = tmp_path / "ep.mp4"
    result = show(version, episode, out=out, every=12)
    manifest = json.loads((version / "dataset.json").read_text())
    frames = next(e["frames"] for e in manifest["episodes"] if e["id"] == episode)
    assert result.video_frames == -(-frames // 12)
    with av.open(str(out)) as container:
        decoded = list(container.decode(video=0))
    assert len(decoded) == result.video_frames
    assert (decoded[0].width, decoded[0].height) == (int(VIDEO_IN[0] * DPI), int(VIDEO_IN[1] * DPI))


def test_cli_errors_name_what_to_do(version, tmp_path):
    from typer.testing import CliRunner

    from democli.cli.app import app

    runner = CliRunner()
    episode, _ = _idle_episode(version)
    res = runner.invoke(app, ["show", str(version), "no_such_episode"])
    assert res.exit_code == 2 and "has no episode 'no_such_episode'" in res.output
    res = runner.invoke(app, ["show", str(version), episode, "-o", str(tmp_path / "x.gif")])
    assert res.exit_code == 2 and ".png" in res.output and ".mp4" in res.output
    out = tmp_path / "ep.png"
    res = runner.invoke(app, ["show", str(version), episode, "-o", str(out)])
    assert res.exit_code == 0 and out.is_file()
    res = runner.invoke(app, ["show", str(version), episode, "-o", str(out)])
    assert res.exit_code == 2 and "--force" in res.output
