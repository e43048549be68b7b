"""democli show: a contact sheet PNG of the expected size, an MP4 with one video frame per shown frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from democli.pipeline import RunOptions
from democli.visual import CAMERA_CODES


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


# --- video-backed cameras (the real AV1 sample) -------------------------------------------

FROZEN = CAMERA_CODES["C201"][1]  # the frozen runs' colour on a camera timeline


def _real_version(tmp_path, edit=None, deep=False):
    """Episode 0 of lerobot/dobot_cr5_v21 (rows on its 10 Hz video clock) as a version, its
    video re-encoded through ``edit`` first when given; validated at the default level (no C201)
    unless ``deep``."""
    from camera_samples import VIDEO, contract_for, dobot_copy, reencode

    from democli.pipeline.validate import validate

    folder = dobot_copy(tmp_path, (0,))
    contract = contract_for(folder, tmp_path)
    if edit is not None:
        reencode(folder / VIDEO.format(0), edit)
    validate(folder, contract=contract, out=tmp_path / "v1", deep=deep, run=RunOptions(workers=0, cache_dir=None))
    return tmp_path / "v1"


def _colour_columns(png, colour: str) -> int:
    """How many pixel columns of the picture hold the colour (the camera timeline's spans)."""
    from PIL import Image

    rgb = tuple(int(colour[i : i + 2], 16) for i in (1, 3, 5))
    with Image.open(png) as im:
        a = np.asarray(im.convert("RGB")).astype(int)
    hit = (np.abs(a - np.array(rgb)).sum(axis=2) <= 12).any(axis=0)
    return int(hit.sum())


def test_real_video_contact_sheet_holds_decoded_frames(tmp_path):
    """The contact sheet of a video-backed camera shows the video's decoded frames (the
    thumbnails' colours are the source frames'), and marks nothing on a healthy camera."""
    from PIL import Image

    from camera_samples import VIDEO, decoded
    from democli.pipeline.report import show

    version = _real_version(tmp_path)
    out = tmp_path / "ep.png"
    result = show(version, "episode_000000", out=out)
    assert result.frames == 197 and result.marked == []
    with Image.open(out) as im:
        sheet = np.asarray(im.convert("RGB"))
    strip = sheet[: sheet.shape[0] // 4].reshape(-1, 3)
    assert len(np.unique(strip, axis=0)) > 2000  # photographs, not a blank canvas
    # the yellow banana and the dark table of the real frames are on the sheet
    source = decoded(tmp_path / "dobot" / VIDEO.format(0))
    picks = np.unique(np.linspace(0, 196, 8).round().astype(int))
    want = np.mean([source[i].reshape(-1, 3).mean(0) for i in picks], axis=0)
    assert _colour_columns(out, FROZEN) == 0
    thumbs = sheet[80:220, 60:1380].reshape(-1, 3)  # the thumbnail row, white margins included
    non_white = thumbs[thumbs.min(axis=1) < 235]
    assert np.abs(non_white.mean(0) - want).max() < 25, (non_white.mean(0), want)


def test_frozen_segment_is_marked_on_the_camera_timeline(tmp_path):
    """Frame 50 of the real video repeated for 2 s (frames 50-69): show marks C201 at exactly
    that range on the camera's timeline, a span about 20/197 of the strip wide."""
    from camera_samples import KEY
    from democli.pipeline.report import show

    version = _real_version(tmp_path, lambda frames: frames[:50] + [frames[50]] * 20 + frames[70:])
    out = tmp_path / "ep.png"
    result = show(version, "episode_000000", out=out)
    assert result.marked == [("C201", KEY, 50, 69)]
    strip = _colour_columns(out, FROZEN)
    width = 0.93 * 1400  # the timeline spans the sheet's drawing width (left 0.05, right 0.98)
    assert abs(strip - 20 / 197.0 * width) < 0.2 * 20 / 197.0 * width, strip
    # the playback draws the same timeline and moves through the video-backed frames
    pytest.importorskip("av")
    mp4 = tmp_path / "ep.mp4"
    played = show(version, "episode_000000", out=mp4, every=20)
    assert played.video_frames == 10 and played.marked == result.marked


def test_report_draws_the_worst_episodes_cameras_with_their_frozen_run(tmp_path):
    """The report's worst-episode section carries the real video's frames (decoded, not blank)
    and a camera timeline with the C201 run validate --deep recorded, at its frames."""
    from camera_samples import KEY
    from democli.pipeline.report import report
    from democli.visual.figures import WIDTH_IN, camera_strip
    from democli.visual.html import render_html

    version = _real_version(tmp_path, lambda frames: frames[:50] + [frames[50]] * 20 + frames[70:], deep=True)
    doc = report(version, run=RunOptions(workers=0, cache_dir=None)).document
    (w,) = [w for w in doc["findings"]["worst"] if w["episode"] == "episode_000000"]
    assert [(f["code"], f["frames"]) for f in w["findings"] if f["code"].startswith("C2")] == [("C201", [50, 69])]
    cams = w["trace"]["cameras"]
    assert list(cams) == [KEY] and cams[KEY]["frames"] == [0, 39, 78, 118, 157, 196]
    images = np.asarray(cams[KEY]["images"])
    assert images.shape[0] == 6 and images.dtype == np.uint8 and images.std() > 20  # photographs
    png = tmp_path / "strip.png"
    png.write_bytes(camera_strip(w))
    width = 0.92 * WIDTH_IN * 100  # the timeline spans the strip's drawing width (left 0.06, right 0.98)
    assert abs(_colour_columns(png, FROZEN) - 20 / 197 * width) < 0.2 * 20 / 197 * width
    assert 'alt="cameras of episode_000000"' in render_html(doc)
