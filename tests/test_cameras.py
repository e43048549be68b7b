"""Video-backed cameras: read like any other key, carried through a version, exported, checked."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import CONTRACT, shared_data
from democli.formats import open_episode, open_input
from democli.infer import infer_contract
from democli.pipeline import RunOptions
from democli.pipeline.export import export
from democli.pipeline.normalize import normalize
from democli.pipeline.split import split
from democli.pipeline.validate import validate

DOBOT = "lerobot/dobot_cr5_v21"
RUN = RunOptions(workers=1, cache_dir=None)


def _chain(src: Path, contract: Path, tmp: Path) -> Path:
    validate(src, contract=contract, out=tmp / "v1", run=RUN)
    split(tmp / "v1", out=tmp / "v2", ratios="train=0.5,val=0.25,test=0.25", run=RUN)
    normalize(tmp / "v2", out=tmp / "v3", run=RUN)
    return tmp / "v3"


@pytest.fixture(scope="module")
def video_lerobot(tmp_path_factory) -> Path:
    """A LeRobot v3.0 dataset whose two cameras are h264 videos (4 synthetic episodes)."""
    from democli.synth import synthesize

    tmp = tmp_path_factory.mktemp("videods")
    synthesize(tmp / "raw", episodes=4, seed=5, faults="none")
    version = _chain(tmp / "raw", CONTRACT, tmp)
    export(version, to="lerobot", out=tmp / "lr", video=True, codec="h264", run=RUN)
    return tmp / "lr"


def _inferred(src: Path, tmp: Path) -> Path:
    text = infer_contract(src).text
    path = tmp / "c.yaml"
    path.write_text(text)
    return path


def test_infer_names_the_video_source(video_lerobot, tmp_path):
    text = _inferred(video_lerobot, tmp_path).read_text()
    assert 'source: "video:observation.images.wrist"' in text
    assert 'source: "video:observation.images.external"' in text


def test_video_backed_cameras_export_to_lerobot_and_rlds(video_lerobot, tmp_path):
    """The chain from a video-backed input exports its cameras: the PNG frames of the LeRobot
    export are the source video's decoded frames, bit for bit."""
    contract = _inferred(video_lerobot, tmp_path)
    version = _chain(video_lerobot, contract, tmp_path)
    assert sorted(p.name for p in (version / "sources" / "videos").iterdir()) == [
        "observation.images.external",
        "observation.images.wrist",
    ]
    out = export(version, to="lerobot", out=tmp_path / "e1", run=RUN)
    assert out.episodes == 4
    rlds = export(version, to="rlds", out=tmp_path / "e2", run=RUN)
    assert rlds.episodes == 4

    src = open_input(video_lerobot)
    exported = open_input(tmp_path / "e1")
    for ref_src, ref_out in zip(src.refs, exported.refs):
        a = open_episode(src.root, ref_src).read("observations/images.wrist")
        out_ep = open_episode(exported.root, ref_out)
        (key,) = [k for k in out_ep.arrays if k.endswith("images.wrist")]
        b = out_ep.read(key)
        assert a.shape == b.shape and a.dtype == np.uint8
        assert np.array_equal(a, b)


def test_real_dobot_version_carries_its_videos(tmp_path):
    """The real AV1 sample: validate -o links every video into sources/, and the version's
    episodes decode their camera there (the export used to fail with KeyError on it)."""
    data = shared_data(DOBOT)
    contract = _inferred(data, tmp_path)
    validate(data, contract=contract, out=tmp_path / "v1", run=RunOptions(workers=2, cache_dir=None))
    videos = sorted((tmp_path / "v1" / "sources" / "videos").rglob("*.mp4"))
    assert len(videos) == 10
    inp = open_input(tmp_path / "v1")
    from democli.contract import load_contract

    c = load_contract(tmp_path / "v1" / "contract.yaml")
    ep = open_episode(inp.root, inp.refs[3], c)
    key = "observations/images.top"
    assert ep.arrays[key].shape == (209, 480, 640, 3)
    times = ep.frame_times(key)
    assert len(times) == 209 and np.allclose(np.diff(times), 0.1)
    frames = ep.read_slice(key, 200, 209)
    assert frames.shape == (9, 480, 640, 3) and frames.dtype == np.uint8


def test_untouched_real_video_stays_quiet(tmp_path):
    """The real AV1 episodes (their rows put on the video's 10 Hz clock): no C finding at either
    cost level, while the sample's own capture times are C102 on every episode."""
    from camera_samples import KEY, contract_for, dobot_copy, validate_cameras

    folder = dobot_copy(tmp_path, (0, 5))
    contract = contract_for(folder, tmp_path)
    for deep in (False, True):
        assert validate_cameras(folder, contract, deep)["findings"] == []
    original = validate_cameras(shared_data(DOBOT), contract, False)["findings"]
    assert {(f["code"], f["key"]) for f in original} == {("C102", KEY)}
    assert {f["episode"] for f in original} == {f"episode_{i:06d}" for i in range(10)}


def test_hdf5_image_stream_black_second(tmp_path):
    """The content rules see HDF5 image streams too: a black second in the wrist camera of a
    canonical episode is C202 on exactly those frames; the clean episodes stay quiet."""
    import h5py

    from democli.synth import synthesize

    synthesize(tmp_path / "raw", episodes=3, seed=3, faults="none")
    episode = tmp_path / "raw" / "episode_000001.h5"
    with h5py.File(episode, "r+") as f:
        images = f["observations/image_wrist"]
        images[20:30] = np.zeros((10,) + images.shape[1:], dtype=images.dtype)
    for deep in (False, True):
        report = validate(tmp_path / "raw", contract=CONTRACT, select=("C",), deep=deep, run=RUN).report
        got = [(f["code"], f["episode"], f["key"], f["frames"]) for f in report["findings"]]
        if deep:
            assert got == [("C202", "episode_000001", "observations/image_wrist", [20, 29])]
        else:  # the sample may or may not land in the black second; nothing else may fire
            assert all(g[0] == "C202" and 20 <= g[3][0] <= g[3][1] <= 29 for g in got)


def _version_of_real_video(tmp_path: Path, episodes=(0, 5)) -> Path:
    from camera_samples import contract_for, dobot_copy

    folder = dobot_copy(tmp_path, episodes)
    contract = contract_for(folder, tmp_path)
    validate(folder, contract=contract, out=tmp_path / "v1", run=RUN)
    split(tmp_path / "v1", out=tmp_path / "v2", ratios="train=1,val=0,test=0", run=RUN)
    normalize(tmp_path / "v2", out=tmp_path / "v3", run=RUN)
    return tmp_path / "v3"


def test_lerobot_to_lerobot_copies_the_encoded_video(tmp_path):
    """The real AV1 episodes (on the 10 Hz clock) exported to LeRobot with --video: the packets
    are copied, so every decoded frame of the export equals the source's bit for bit, and the
    export's episodes point at their segments."""
    from camera_samples import KEY, VIDEO, decoded

    version = _version_of_real_video(tmp_path)
    result = export(version, to="lerobot", out=tmp_path / "e", video=True, run=RUN)
    assert result.episodes == 2
    out = open_input(tmp_path / "e")
    info = json.loads((tmp_path / "e" / "meta" / "info.json").read_text())
    (feature,) = [k for k, v in info["features"].items() if v["dtype"] == "video"]
    assert info["features"][feature]["info"]["video.codec"] == "av1"
    src = tmp_path / "dobot"
    for ref, index in zip(out.refs, (0, 5)):
        ep = open_episode(out.root, ref)
        (key,) = [k for k in ep.arrays if k.endswith("images.top")]
        assert np.array_equal(ep.read(key), np.stack(decoded(src / VIDEO.format(index))))
        assert len(ep.frame_times(key)) == ep.arrays[key].frames
    assert KEY


def test_stream_copy_refused_with_a_reason_when_the_codec_differs(tmp_path):
    """--codec h264 over an AV1 source: re-encoded, and the plan names why."""
    from democli.exporters import Job
    from democli.exporters.video import copy_plan

    version = _version_of_real_video(tmp_path, (5,))
    from democli.contract import load_contract
    from democli.exporters.vectors import layout_of

    contract = load_contract(version / "contract.yaml")
    inp = open_input(version)
    layout = layout_of(contract)
    job = Job(inp.root, contract, layout, "x", [], {r.id: r for r in inp.refs}, {}, video=True, codec="h264")

    class Info:
        id = inp.refs[0].id

    plan = copy_plan(job, layout.images[0][0], [Info()])
    assert plan.codec is None and plan.reason == (
        "episode_000005: observations/images.top is av1, --codec h264 asks for another codec"
    )
    job.codec = "libsvtav1"
    assert copy_plan(job, layout.images[0][0], [Info()]).reason is None


def test_a_changed_video_is_not_answered_from_the_result_cache(tmp_path):
    """The result cache keys a LeRobot episode on its video files too: a video cut short after a cached
    run is read again (C103), never served the earlier, clean result."""
    from camera_samples import VIDEO, contract_for, dobot_copy, reencode

    folder = dobot_copy(tmp_path)
    contract = contract_for(folder, tmp_path)
    run = RunOptions(workers=0, cache_dir=tmp_path / "cache")
    first = validate(folder, contract=contract, select=("C",), run=run)
    assert first.report["findings"] == [] and first.cached == 0
    again = validate(folder, contract=contract, select=("C",), run=run)
    assert again.cached == 1 and again.report["findings"] == []
    reencode(folder / VIDEO.format(0), lambda frames: frames[:-30])
    changed = validate(folder, contract=contract, select=("C",), run=run)
    assert changed.cached == 0
    assert [f["code"] for f in changed.report["findings"]] == ["C103"]


def _skewed(tmp_path: Path, offsets: dict[str, float], frames=(50, 80)) -> dict:
    """Three clean synthetic episodes; episode 1's cameras captured ``offsets`` (seconds) off
    their ticks over ``frames``; validated with the timing and cross-camera rules only."""
    import h5py

    from democli.synth import synthesize

    synthesize(tmp_path / "raw", episodes=3, seed=3, faults="none")
    a, b = frames
    with h5py.File(tmp_path / "raw" / "episode_000001.h5", "r+") as f:
        ts = f["timestamps"][()]
        for key, offset in offsets.items():
            d = f[f"observation_timestamps/{key}"]
            cap = d[()]
            cap[a : b + 1] = ts[a : b + 1] + offset
            d[...] = cap
    return validate(tmp_path / "raw", contract=CONTRACT, select=("T105", "C3"), run=RUN).report


def test_camera_skew_finds_the_injected_run_and_nothing_else(tmp_path):
    """Cameras 24 ms apart over frames 50-80, each 12 ms off its tick (inside T105's 15 ms):
    one C301 with exactly that range; the other episodes and frames stay quiet."""
    report = _skewed(tmp_path, {"image_wrist": 0.012, "image_external": -0.012})
    got = [(f["code"], f["episode"], f["key"], f["frames"]) for f in report["findings"]]
    assert got == [("C301", "episode_000001", "observations/image_external", [50, 80])]
    assert "up to 24.0 ms apart at frames 50-80 (limit 15 ms)" in report["findings"][0]["message"]


def test_one_late_camera_is_t105_not_also_c301(tmp_path):
    """+40 ms on the wrist camera over frames 50-80: the camera is off its own tick, which is
    T105's finding; C301 does not report the same fault a second time."""
    report = _skewed(tmp_path, {"image_wrist": 0.040})
    got = [(f["code"], f["episode"], f["key"], f["frames"]) for f in report["findings"]]
    assert got == [("T105", "episode_000001", "observation_timestamps/image_wrist", [50, 80])]


def test_camera_skew_limit_comes_from_the_contract(tmp_path):
    """quality.cameras.max_camera_skew_ms replaces the 15 ms: at 30 ms the 24 ms pass."""
    import yaml

    from democli.synth import synthesize

    d = yaml.safe_load(CONTRACT.read_text())
    d.setdefault("quality", {}).setdefault("cameras", {})["max_camera_skew_ms"] = 30
    contract = tmp_path / "c.yaml"
    contract.write_text(yaml.safe_dump(d))
    synthesize(tmp_path / "raw", episodes=1, seed=3, faults="none")
    import h5py

    with h5py.File(tmp_path / "raw" / "episode_000000.h5", "r+") as f:
        ts = f["timestamps"][()]
        for key, offset in (("image_wrist", 0.012), ("image_external", -0.012)):
            f[f"observation_timestamps/{key}"][10:20] = ts[10:20] + offset
    assert validate(tmp_path / "raw", contract=contract, select=("C3",), run=RUN).report["findings"] == []


def test_camera_skew_is_quiet_on_clean_synthetic_data(clean_sample):
    """50 clean synthetic episodes (two cameras, capture latencies of 3-8 ms each): no C301."""
    report = validate(clean_sample, contract=CONTRACT, select=("C3",), run=RUN).report
    assert report["episodes"]["checked"] == 50 and report["findings"] == []


def _hashes(version: Path) -> dict[str, str]:
    return {e["id"]: e["hash"] for e in json.loads((version / "dataset.json").read_text())["episodes"]}


def test_content_hash_covers_video_backed_cameras(tmp_path):
    """Two copies of the real sample that differ only in episode 1's video (a black second
    re-encoded in; parquet and metadata untouched): episode 1 hashes apart, episode 0 — the same
    files — hashes alike, every run; democli diff names episode 1 changed, not unchanged."""
    from camera_samples import VIDEO, contract_for, dobot_copy, reencode
    from democli.lineage import diff

    a = dobot_copy(tmp_path / "a", (0, 1))
    b = dobot_copy(tmp_path / "b", (0, 1))
    contract = contract_for(a, tmp_path)

    def black(frames):
        return frames[:40] + [np.zeros_like(f) for f in frames[40:50]] + frames[50:]

    reencode(b / VIDEO.format(1), black)
    for name, src in (("va1", a), ("va2", a), ("vb", b)):
        validate(src, contract=contract, out=tmp_path / name, run=RUN)
    ha, again, hb = _hashes(tmp_path / "va1"), _hashes(tmp_path / "va2"), _hashes(tmp_path / "vb")
    assert ha == again
    assert ha["episode_000000"] == hb["episode_000000"]
    assert ha["episode_000001"] != hb["episode_000001"]
    d = diff(tmp_path / "va1", tmp_path / "vb")
    assert d["changed"] == ["episode_000001"] and d["unchanged"] == 1


def test_content_hash_reads_only_the_container_index(tmp_path, monkeypatch):
    """Hashing a video-backed camera decodes nothing: the packets' digests come from the index."""
    from camera_samples import contract_for, dobot_copy

    import democli.formats.video as video

    folder = dobot_copy(tmp_path, (0,))
    contract = contract_for(folder, tmp_path)

    def no_decoding(*args, **kwargs):
        raise AssertionError("decoded a frame to hash an episode")

    monkeypatch.setattr(video, "decode", no_decoding)
    monkeypatch.setattr(video, "decode_at", no_decoding)
    from democli.contract import load_contract
    from democli.formats import open_episode, open_input
    from democli.stages.validate import content_hash

    inp = open_input(folder)
    with open_episode(inp.root, inp.refs[0], load_contract(contract)) as ep:
        first = content_hash(ep)
    with open_episode(inp.root, inp.refs[0], load_contract(contract)) as ep:
        assert content_hash(ep) == first


def test_sampled_frames_are_the_frames_of_a_full_decode(video_lerobot):
    """decode_at (the default level's sample, show's contact sheet, the export's statistics)
    returns, for an episode in the middle of a v3.0 file, the very frames a sequential decode of
    its segment gives, at the picked indices; the picks sit on keyframes."""
    from democli.formats.video import decode_at, keyframe_picks

    inp = open_input(video_lerobot)
    ref = inp.refs[2]  # its segment starts well inside the concatenated file
    with open_episode(inp.root, ref) as ep:
        path = ep.video_keys()[0]
        file, index, (t0, t1) = ep.video_segment(path)
        first, stop = index.segment(t0, t1)
        assert first > 0
        n = stop - first
        every = ep.read_slice(path, 0, n)
        picks = keyframe_picks(index, first, stop, 8)
        assert len(picks) == 8 and np.isin(index.times[first + picks], index.keyframes).all()
        got = ep.read_frames(path, [0, 3, n // 2, n - 1])
        assert np.array_equal(got, every[[0, 3, n // 2, n - 1]])
        lumas = [y for _t, y in decode_at(file, index.times[first + picks], luma_step=4, frame_s=index.frame_s)]
        want = every[picks][:, ::4, ::4].astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
        assert len(lumas) == 8 and np.abs(np.stack(lumas) - want).mean() < 3.0  # Y plane vs RGB: rounding only


def test_seeking_to_a_frame_gives_that_frame_with_b_frames_and_late_landings(tmp_path, monkeypatch):
    """decode_at seeks to the wanted frame's own time. In an h264 file with B-frames (keyframes
    decoded before they are presented), and with a demuxer that lands after the time asked for
    (here: every seek moved 0.35 s later, so decode_at must seek again earlier), every frame
    asked for (keyframes, frames between them, all of them) is the frame a sequential decode
    gives at that time."""
    import av

    from democli.formats import video
    from democli.formats.video import decode_at, read_index

    path = tmp_path / "bframes.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=10, options={"g": "6", "bf": "3", "preset": "medium"})
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        for k in range(40):  # every frame its own grey level and bar length
            img = np.full((48, 64, 3), (k * 6) % 256, np.uint8)
            img[:8, : 8 + k] = 255 - img[0, 0]
            vf = av.VideoFrame.from_ndarray(img, format="rgb24")
            vf.pts = k
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)
    with av.open(str(path)) as c:
        st = c.streams.video[0]
        late = [p for p in c.demux(st) if p.pts is not None and p.is_keyframe and p.dts < p.pts]
        assert late, "the fixture must have keyframes decoded before they are presented"
        tb = float(st.time_base)
        c.seek(0)
        full = {round(f.pts * tb, 6): f.to_ndarray(format="rgb24") for f in c.decode(st)}
    index = read_index(path)
    assert len(full) == len(index.times) == 40

    def check() -> None:
        for wanted in (index.keyframes, index.times[[3, 11, 20, 33]], index.times):
            got = list(decode_at(path, np.asarray(wanted), frame_s=index.frame_s))
            assert [round(t, 6) for t, _f in got] == [round(float(t), 6) for t in wanted]
            assert all(np.array_equal(f, full[round(t, 6)]) for t, f in got)

    check()

    class Late:  # a container whose seeks land 0.35 s after the time asked for
        def __init__(self, inner):
            self.inner, self.streams = inner, inner.streams

        def seek(self, target, **kw):
            return self.inner.seek(target + int(0.35 / tb), **kw)

        def decode(self, *a):
            return self.inner.decode(*a)

        def close(self):
            self.inner.close()

    real_open = video._open
    monkeypatch.setattr(video, "_open", lambda p: Late(real_open(p)))
    check()


def test_video_facts_reads_the_sample_tables_not_the_media_data(monkeypatch):
    """The F2xx facts of a real AV1 video (frame count, duration) come from its moov box alone:
    the bytes read are the moov box and the top-level box headers, a small share of the file
    (whose media data grows with the episode), and the facts are the container's."""
    import io

    from democli.formats import mp4
    from democli.formats.video import read_index

    video = shared_data(DOBOT) / "videos/chunk-000/observation.images.top/episode_000003.mp4"
    read = [0]

    class Counting(io.FileIO):
        def read(self, size=-1):
            data = super().read(size)
            read[0] += len(data)
            return data

    monkeypatch.setattr(mp4, "open", lambda fd, mode: Counting(fd, "rb", closefd=True), raising=False)
    facts = mp4.video_facts(video)
    index = read_index(video)
    assert facts.frames == len(index.times) == 209
    assert abs(facts.duration_s - len(index.times) * index.frame_s) < 1e-9
    assert 0 < read[0] < video.stat().st_size / 20
