"""democli report: the numbers equal the sidecars' and the episodes', the page is self-contained
and renders in a real browser, the merge is exact and independent of workers."""

from __future__ import annotations

import base64
import io
import itertools
import json
import os
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import h5py
import numpy as np
import pytest

from democli.pipeline import RunOptions
from democli.visual import accumulate as acc

RUN = RunOptions(workers=2, cache_dir=None)
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """validate -> clean -> filter -> split -> normalize on synthetic episodes with clipped, idle and NaN faults."""
    from democli.pipeline.clean import clean
    from democli.pipeline.filter import filter_episodes
    from democli.pipeline.normalize import normalize
    from democli.pipeline.split import split
    from democli.pipeline.validate import validate
    from democli.synth import synthesize

    base = tmp_path_factory.mktemp("report")
    raw = base / "raw"
    synthesize(raw, episodes=36, seed=5, faults="saturation=0.12,idle_pause=0.1,nan=0.06", workers=2)
    validate(raw, out=base / "v1", run=RUN)
    clean(base / "v1", out=base / "v2", run=RUN)
    filter_episodes(base / "v2", out=base / "v3", run=RUN)
    split(base / "v3", out=base / "v4", run=RUN)
    normalize(base / "v4", out=base / "v5", run=RUN)
    return base


@pytest.fixture(scope="module")
def built(chain):
    from democli.pipeline.report import report

    return report(chain / "v5", out=chain / "report.html", run=RUN)


def _read(path: Path):
    return json.loads(path.read_text(encoding="utf-8"))


def test_numbers_equal_the_sidecars(chain, built):
    doc = built.document
    v = chain / "v5"
    manifest = _read(v / "dataset.json")
    assert doc["summary"]["episodes"] == len(manifest["episodes"])
    assert doc["summary"]["frames"] == sum(e["frames"] for e in manifest["episodes"])
    assert doc["normalization"]["features"] == _read(v / "stats.json")["features"]
    assert doc["splits"]["counts"] == _read(v / "splits.json")["counts"]
    assert doc["summary"]["by_split"] == _read(v / "splits.json")["counts"]
    # findings: every stage report in the lineage, code by code
    stages = {s["version"]: s for s in doc["findings"]["stages"]}
    for name in ("v1", "v2", "v3"):
        stage = next(p for p in (chain / name / "reports").glob("*.json"))
        recorded = _read(stage)
        assert stages[name]["counts"] == recorded["counts"]
        label = stages[name]["label"]
        for code, n in recorded["counts"].items():
            row = next(r for r in doc["findings"]["by_code"] if r["code"] == code)
            assert row["counts"][label] == n
    # the lineage's removals equal removed.json
    removed = {s["version"]: s for s in doc["summary"]["lineage"]}
    for name in ("v2", "v3"):
        assert removed[name]["removed"] == len(_read(chain / name / "removed.json")["removed"])
    # quality: the kept episodes' scores are quality.json's, and each variant's cut separates kept from dropped
    quality = _read(v / "quality.json")
    assert doc["quality"]["scores"] == {eid: q.get("score") for eid, q in sorted(quality["episodes"].items())}
    dropped = [r for r in _read(chain / "v3" / "removed.json")["removed"] if r["reason"] == "score"]
    assert dropped, "the fixture must drop some episodes by score"
    assert sum(len(x["removed"]) for x in doc["quality"]["variants"].values()) == len(dropped)
    for variant in doc["quality"]["variants"].values():
        if variant["cut"] is not None:
            assert max(variant["removed"]) < variant["cut"] < min(variant["kept"])


def test_coverage_cells_equal_a_hand_count(chain, built):
    from democli.contract import load_contract

    c = load_contract(chain / "v5" / "contract.yaml")
    manifest = _read(chain / "v5" / "dataset.json")
    counts: dict[tuple, int] = {}
    seen: dict[str, set] = {a: set(map(str, c.metadata_allowed.get(a, ()))) for a in c.coverage_axes}
    for e in manifest["episodes"]:
        with h5py.File(chain / "v5" / e["source"]["path"], "r") as f:
            md = json.loads(f.attrs["metadata"])
        cell = tuple(str(md[a]) for a in c.coverage_axes)
        counts[cell] = counts.get(cell, 0) + 1
        for a, value in zip(c.coverage_axes, cell):
            seen[a].add(value)
    cov = built.document["coverage"]
    assert cov["axes"] == list(c.coverage_axes)
    got = {tuple(row["cell"][a] for a in c.coverage_axes): row["episodes"] for row in cov["cells"]}
    expected = {cell: counts.get(cell, 0) for cell in itertools.product(*(sorted(seen[a]) for a in c.coverage_axes))}
    assert got == expected
    assert {tuple(u["cell"][a] for a in c.coverage_axes) for u in cov["under_filled"]} == {
        cell for cell, n in expected.items() if n < c.min_per_cell
    }


def test_histograms_count_every_frame_and_call_out_clipping(chain, built):
    doc = built.document
    manifest = _read(chain / "v5" / "dataset.json")
    frames = sum(e["frames"] for e in manifest["episodes"])
    for path, entry in doc["histograms"].items():
        for d in entry["dims"]:
            assert d["total"] + d["nonfinite"] == frames, (path, d["dim"])
            assert sum(d["counts"]) == d["total"]
    assert doc["workspace"]["frames"] == frames
    for p in doc["workspace"]["projections"].values():
        assert sum(map(sum, p["counts"])) == frames
    # the clipped episodes V103 found are the ones the histogram counts; the dimension is called
    # saturated only when over the contract's saturation_fraction of all its frames sit at a bound
    present = {e["id"] for e in manifest["episodes"]}
    v103 = {
        f["episode"]
        for f in _read(chain / "v1" / "reports" / "validate.json")["findings"]
        if f["code"] == "V103" and f["episode"] in present
    }
    assert v103, "the fixture must keep clipped episodes"
    delta = doc["histograms"]["actions/delta_ee"]["dims"]
    assert 0 < max(d["saturated_episodes"] for d in delta) <= len(v103)
    from democli.contract import load_contract

    fraction = load_contract(chain / "v5" / "contract.yaml").saturation_fraction
    assert [d["saturated"] for d in delta] == [d["at_bound_share"] > fraction for d in delta]
    gripper = doc["histograms"]["actions/gripper"]["dims"][0]
    assert not gripper["saturated"] and not gripper["bimodal"]  # binary keys are never either


def test_operator_table_is_the_filters_judged_before_its_drops(chain, built):
    quality = _read(chain / "v5" / "quality.json")
    report = _read(chain / "v3" / "reports" / "filter.json")
    ops = built.document["operators"]
    # the one table info shows too: the filter's, over every episode it scored, before its drops
    assert ops["source"] == "quality.json" and ops["rows"] == quality["operators"]
    assert ops["episodes"] == report["episodes"]["checked"] > built.document["summary"]["episodes"]
    q201 = sorted(f["message"].split(":")[0].split()[1] for f in report["findings"] if f["code"] == "Q201")
    assert ops["flagged"] == q201


def test_operator_table_before_filter_is_over_the_versions_episodes(chain):
    from democli.pipeline.report import report

    doc = report(chain / "v2", run=RUN).document
    ops = doc["operators"]
    assert ops["source"] == "episodes"
    assert sum(r["episodes"] for r in ops["rows"].values()) + ops["unknown"] == doc["summary"]["episodes"]
    assert {op: r["episodes"] for op, r in ops["rows"].items()} == doc["summary"]["by_operator"]


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.urls: list[str] = []
        self.ids: set[str] = set()

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if name in ("src", "href", "action", "poster", "data") and value is not None:
                self.urls.append(value)
            if name == "id":
                self.ids.add(value)


def test_page_is_self_contained(built, chain):
    from PIL import Image

    html = (chain / "report.html").read_text(encoding="utf-8")
    refs = _Refs()
    refs.feed(html)
    images = [u for u in refs.urls if u.startswith("data:")]
    assert len(images) >= 8
    for u in refs.urls:
        assert u.startswith("data:image/png;base64,") or u.startswith("#"), u
        if u.startswith("#"):
            assert u[1:] in refs.ids, f"link {u} has no target"
    for u in images:
        with Image.open(io.BytesIO(base64.b64decode(u.split(",", 1)[1]))) as im:
            im.load()
            assert im.width >= 400 and im.height >= 150
    assert "http://" not in html and "https://" not in html and "@import" not in html
    for w in built.document["findings"]["worst"]:
        assert f'href="#episode-{w["episode"]}"' in html


def test_page_renders_in_chromium(built, chain, tmp_path):
    if CHROMIUM is None:
        if os.environ.get("CI") == "true":
            pytest.fail("chromium is not installed; CI must install it (Debian package chromium)")
        pytest.skip("chromium is not installed here (Debian package chromium)")
    from PIL import Image, ImageStat

    shot = tmp_path / "shot.png"
    subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--screenshot={shot}",
            "--window-size=1280,2000",
            (chain / "report.html").as_uri(),
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    with Image.open(shot) as im:
        assert im.size == (1280, 2000)
        stat = ImageStat.Stat(im.convert("L"))
        assert stat.stddev[0] > 20, "the screenshot is blank"
        # the header's dark band and the page's light body both show: the page was laid out, not an error
        grey = im.convert("L")
        assert grey.getpixel((640, 20)) < 100 and grey.getpixel((1250, 1000)) > 200


def test_same_numbers_with_any_worker_count(chain, built):
    from democli.pipeline.report import render_json, report

    serial = report(chain / "v5", run=RunOptions(workers=0, cache_dir=None))
    assert render_json(serial.document) == render_json(built.document)


def test_page_has_the_same_bytes_whichever_process_draws_its_figures(chain, built):
    from democli.visual.html import render_html

    drawn_here = render_html(built.document)  # no run: every figure in this process
    assert drawn_here.encode("utf-8") == (chain / "report.html").read_bytes()  # built's on 2 workers
    assert drawn_here.count('src="data:image/png;base64,') >= 10


def test_a_figure_that_fails_in_a_worker_raises_its_own_error_here():
    from democli.visual import figures

    broken = ("coverage", ({"axes": ["task"], "cells": [{"episodes": 1}]},))  # a cell without its "cell"
    with pytest.raises(KeyError, match="cell"):
        figures.draw_all([broken, broken], RunOptions(workers=2, cache_dir=None))


def test_dyadic_histograms_merge_exactly_in_any_order():
    rng = np.random.default_rng(3)
    parts = [
        rng.normal(loc, scale, size=n)
        for loc, scale, n in ((0, 1, 200), (5, 0.01, 50), (-3, 10, 300), (2.5, 0, 40), (0.1, 1e-6, 30))
    ]
    merged = []
    for order in (parts, parts[::-1]):
        h = acc.Histogram()
        for x in order:
            h.add(acc.dyadic_partial(x))
        merged.append(h)
    a, b = merged
    assert a.k == b.k and a.start == b.start and np.array_equal(a.counts, b.counts)
    everything = np.concatenate(parts)
    assert a.total == everything.size
    edges, counts = a.display()
    assert sum(counts) == everything.size and len(counts) <= acc.DISPLAY_BINS
    expected, _ = np.histogram(everything, bins=edges)
    assert np.array_equal(expected[:-1], counts[:-1])  # numpy closes the last bin; dyadic bins are half-open
    shifted = acc.Histogram()
    shifted.add(acc.dyadic_partial(parts[0] + 0.5))
    first = acc.Histogram()
    first.add(acc.dyadic_partial(parts[0]))
    assert acc.emd(first, first) == 0.0
    assert acc.emd(first, shifted) == pytest.approx(0.5, abs=2 * 2.0 ** max(first.k, shifted.k))
    assert (a.min, a.max) == (everything.min(), everything.max())
    # episodes each constant but far apart: merged without spanning 2**40 fine bins
    far = acc.Histogram()
    for value in (0.0, 1.0, 1e6):
        far.add(acc.dyadic_partial(np.full(10, value)))
    assert far.total == 30 and far.counts.size <= acc.MAX_BINS
    assert acc.emd(far, first) is not None
    with_nan = acc.dyadic_partial(np.array([1.0, np.nan, np.inf]))
    assert with_nan["nonfinite"] == 2 and sum(with_nan["counts"]) == 1


def test_bimodal_and_sparse_rules():
    rng = np.random.default_rng(0)
    one = acc.Histogram()
    one.add(acc.dyadic_partial(rng.normal(0, 1, 5000)))
    two = acc.Histogram()
    two.add(acc.dyadic_partial(np.concatenate([rng.normal(-3, 0.5, 2500), rng.normal(3, 0.5, 2500)])))
    assert not acc.is_bimodal(one.display()[1])
    assert acc.is_bimodal(two.display()[1])
    grid = np.array([[100, 90, 2], [80, 0, 95], [100, 100, 100]])
    assert acc.sparse_cells(grid) == [[0, 2]]


def test_cli_writes_html_and_json_and_refuses_to_overwrite(chain, built, tmp_path):
    from typer.testing import CliRunner

    from democli.cli.app import app

    runner = CliRunner()
    out = tmp_path / "r.html"
    res = runner.invoke(
        app,
        [
            "report",
            str(chain / "v5"),
            "-o",
            str(out),
            "-j",
            "2",
            "--report-format",
            "json",
            "--report-file",
            str(tmp_path / "r.json"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert out.read_text(encoding="utf-8").startswith("<!DOCTYPE html>")
    doc = json.loads((tmp_path / "r.json").read_text(encoding="utf-8"))
    assert doc["normalization"]["features"] == _read(chain / "v5" / "stats.json")["features"]
    res = runner.invoke(app, ["report", str(chain / "v5"), "-o", str(out), "-j", "0"])
    assert res.exit_code == 2 and "already exists" in res.output and "--force" in res.output
    res = runner.invoke(app, ["report", str(chain / "raw"), "-j", "0"])
    assert res.exit_code == 2 and "needs a version folder" in res.output
    res = runner.invoke(app, ["report", str(chain / "v5"), "-o", str(tmp_path / "r.pdf")])
    assert res.exit_code == 2 and "HTML" in res.output


def test_report_on_a_first_version_without_sidecars(chain):
    from democli.pipeline.report import report

    doc = report(chain / "v1", run=RunOptions(workers=2, cache_dir=None)).document
    assert doc["quality"] is None and doc["splits"] is None and doc["normalization"] is None
    assert doc["summary"]["episodes"] == len(_read(chain / "v1" / "dataset.json")["episodes"])
    # validate keeps episodes with NaNs: they are counted, not binned
    assert any(d["nonfinite"] for d in doc["histograms"]["actions/delta_ee"]["dims"])


def test_cli_help_does_not_import_matplotlib():
    import sys

    code = "import sys; from democli.cli.app import app; print('matplotlib' in sys.modules)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "False"


def test_a_raw_stream_finding_is_shaded_at_its_time(tmp_path, monkeypatch):
    """T106 counts the raw stream's own samples: the trace shades it at those samples' times on
    the episode's clock, not at a control frame of the same number (clamped to the last)."""
    from democli.pipeline.report import report
    from democli.pipeline.validate import validate
    from democli.synth import synthesize
    from democli.visual import figures

    raw = tmp_path / "raw"
    synthesize(raw, episodes=3, seed=2, faults="none", workers=1)
    target = raw / "episode_000001.h5"
    gap_from, gap_to = 1.50, 1.80  # seconds after the first control tick: the stream is silent here
    with h5py.File(target, "r+") as f:
        t0 = float(f["timestamps"][0])
        data, stamps = f["raw/wrist_force/data"][()], f["raw/wrist_force/timestamps"][()]
        keep = (stamps - t0 < gap_from) | (stamps - t0 >= gap_to)
        for name, arr in (("data", data[keep]), ("timestamps", stamps[keep])):
            del f[f"raw/wrist_force/{name}"]
            f[f"raw/wrist_force/{name}"] = arr
        before = float(stamps[keep][stamps[keep] - t0 < gap_from][-1])  # the last sample before the gap
    validate(raw, out=tmp_path / "v1", run=RUN)
    doc = report(tmp_path / "v1", run=RUN).document
    w = next(w for w in doc["findings"]["worst"] if w["episode"] == "episode_000001")
    t106 = [f for f in w["findings"] if f["code"] == "T106"]
    assert len(t106) == 1 and t106[0]["key"] == "raw/wrist_force"
    # its frames are raw samples: far past the episode's control frames, which is how the bug clamped it
    assert t106[0]["frames"][0] > w["trace"]["frames"][-1]
    assert w["codes"] == ["T106"]  # nothing else flagged
    (span,) = figures.finding_spans(w)
    assert span[0] == pytest.approx(before - t0, abs=1e-6)
    assert span[1] == pytest.approx(gap_to, abs=0.02)  # the first one after it
    assert span[1] < w["trace"]["t"][-1] - t0 - 1.0  # not at the episode's end
    # the figure draws exactly those spans
    pytest.importorskip("matplotlib")
    import matplotlib.axes

    drawn = []
    original = matplotlib.axes.Axes.axvspan
    monkeypatch.setattr(
        matplotlib.axes.Axes, "axvspan", lambda self, a, b, **kw: drawn.append((a, b)) or original(self, a, b, **kw)
    )
    assert figures.episode_trace(w, {}) is not None
    assert set(drawn) == {span}


def test_two_clipped_episodes_do_not_make_every_dimension_saturated(tmp_path):
    """Issue 20 bug 5: two clipped episodes (about 1% of the version's frames) are counted per
    dimension as V103's episodes, but no dimension of the version is called saturated; a dimension
    is saturated when over saturation_fraction of all its frames sit at a bound (here: dim 5)."""
    from democli.contract import load_contract
    from democli.pipeline.report import report
    from democli.pipeline.validate import validate
    from democli.synth import synthesize

    raw = tmp_path / "raw"
    synthesize(raw, episodes=12, seed=4, faults="none", workers=1)
    frames = {}
    for path in sorted(raw.glob("episode_*.h5")):
        with h5py.File(path, "r+") as f:
            a = f["actions/delta_ee"][()]
            n = len(a)
            frames[path.stem] = n
            a[: int(0.08 * n) + 1, 5] = 1.0  # every episode: dim 5 at its upper bound for 8% of its frames
            if path.stem in ("episode_000003", "episode_000007"):
                a[n - int(0.07 * n) - 1 :, :5] = -1.0  # two episodes clipped in every other dimension
            f["actions/delta_ee"][...] = a
    validate(raw, out=tmp_path / "v1", run=RUN)
    v103 = [f for f in _read(tmp_path / "v1" / "reports" / "validate.json")["findings"] if f["code"] == "V103"]
    assert len({f["episode"] for f in v103}) == 12
    doc = report(tmp_path / "v1", run=RUN).document
    dims = doc["histograms"]["actions/delta_ee"]["dims"]
    fraction = load_contract(tmp_path / "v1" / "contract.yaml").saturation_fraction
    total = sum(frames.values())
    clipped = int(0.07 * frames["episode_000003"]) + 1 + int(0.07 * frames["episode_000007"]) + 1
    for d in dims[:5]:
        assert d["saturated_episodes"] == 2 and d["at_bound"] == clipped
        assert d["at_bound_share"] == pytest.approx(clipped / total) and d["at_bound_share"] < fraction / 2
        assert not d["saturated"], d["dim"]
    assert dims[5]["saturated_episodes"] == 12 and dims[5]["saturated"]
    assert dims[5]["at_bound"] == sum(int(0.08 * n) + 1 for n in frames.values())
