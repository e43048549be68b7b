"""The report's figures, drawn from its numbers (the document) with matplotlib's Agg backend.

Every figure is sized for a laptop screen at DPI (10 inches: 1000 pixels wide), labelled
with units, and returned as PNG bytes; none reads an episode.
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np

from democli.visual import CAMERA_CODES, mark_camera_runs, pyplot

DPI = 100
WIDTH_IN = 10.0
COLS = 4
RANGE_COLOUR = "#c0392b"
FLAG_COLOUR = {"saturated": "#c0392b", "bimodal": "#d35400"}
SPLIT_COLOUR = {"val": "#2e86c1", "test": "#8e44ad"}


def png(fig) -> bytes:
    plt = pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _units(entry: dict[str, Any]) -> str:
    return f" ({entry['units']})" if entry.get("units") else ""


def histogram(path: str, entry: dict[str, Any]) -> bytes:
    """One subplot per dimension: the frame counts, the contract's range bounds, flags in the title."""
    plt = pyplot()
    dims = entry["dims"]
    cols = COLS
    rows = math.ceil(len(dims) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(WIDTH_IN, 2.3 * rows + 0.6), squeeze=False)
    rng = entry.get("range")
    for ax, d in zip(axes.flat, dims):
        if d["counts"]:
            ax.stairs(d["counts"], d["edges"], fill=True, color="#5d6d7e")  # one artist, not a patch per bar
        if rng and d["counts"]:
            _bounds(ax, d["edges"][0], d["edges"][-1], rng)
        flags = [f for f in ("saturated", "bimodal") if d.get(f)]
        title = f"[{d['dim']}]" + (f" {d['name']}" if d.get("name") else "")
        if d.get("saturated"):
            title += f"  saturated in {d['saturated_episodes']} ep."
        elif d.get("bimodal"):
            title += "  bimodal"
        ax.set_title(title, fontsize=9, color=FLAG_COLOUR[flags[0]] if flags else "black")
        ax.set_xlabel(f"value{_units(entry)}", fontsize=8)
        ax.set_ylabel("frames", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(dims) :]:
        ax.axis("off")
    note = f"  (dashed: contract range {rng[0]:g} to {rng[1]:g})" if rng else ""
    fig.suptitle(f"{path}{note}", fontsize=10)
    fig.tight_layout()
    return png(fig)


def _bounds(ax, lo: float, hi: float, rng: list[float]) -> None:
    """Draw the range bounds that lie near the data; a bound far off would squash the bars to a line,
    so it is named in the corner instead."""
    span = max(hi - lo, 1e-12)
    reach = 0.25 * (rng[1] - rng[0])
    view_lo, view_hi = lo - 0.05 * span, hi + 0.05 * span
    off = []
    for bound in rng:
        if lo - reach <= bound <= hi + reach:
            ax.axvline(bound, color=RANGE_COLOUR, linestyle="--", linewidth=1)
            view_lo, view_hi = min(view_lo, bound - 0.02 * span), max(view_hi, bound + 0.02 * span)
        else:
            off.append(f"{bound:g}")
    ax.set_xlim(view_lo, view_hi)
    if off:
        ax.text(
            0.98,
            0.95,
            f"bound {', '.join(off)} off scale",
            transform=ax.transAxes,
            ha="right",
            va="top",
            fontsize=6,
            color=RANGE_COLOUR,
        )


def workspace(ws: dict[str, Any]) -> bytes:
    """xy, xz, yz projections of the occupancy grid; sparse cells marked with a cross."""
    plt = pyplot()
    from matplotlib.colors import LogNorm

    fig, axes = plt.subplots(1, 3, figsize=(WIDTH_IN, 4.0))
    labels = {"xy": ("x (m)", "y (m)"), "xz": ("x (m)", "z (m)"), "yz": ("y (m)", "z (m)")}
    mesh = None
    vmax = max((max(max(r) for r in p["counts"]) for p in ws["projections"].values()), default=1)
    for ax, name in zip(axes, ("xy", "xz", "yz")):
        p = ws["projections"].get(name)
        if p is None:
            ax.axis("off")
            continue
        counts = np.ma.masked_equal(np.asarray(p["counts"], dtype=float), 0)
        mesh = ax.pcolormesh(p["x_edges"], p["y_edges"], counts, cmap="viridis", norm=LogNorm(1, max(vmax, 2)))
        xe, ye = np.asarray(p["x_edges"]), np.asarray(p["y_edges"])
        if p["sparse"]:
            rc = np.asarray(p["sparse"])
            ax.scatter(
                (xe[rc[:, 1]] + xe[rc[:, 1] + 1]) / 2,
                (ye[rc[:, 0]] + ye[rc[:, 0] + 1]) / 2,
                marker="x",
                s=10,
                color=RANGE_COLOUR,
                linewidths=0.8,
            )
        ax.set_xlabel(labels[name][0], fontsize=8)
        ax.set_ylabel(labels[name][1], fontsize=8)
        ax.set_title(f"{name} projection", fontsize=9)
        ax.set_aspect("equal", adjustable="box")
        ax.tick_params(labelsize=7)
    if mesh is not None:
        fig.colorbar(mesh, ax=list(axes), shrink=0.8, label="frames per cell")
    fig.suptitle(
        f"end-effector workspace ({', '.join(ws['keys'])}; {ws['display_cell_m'] * 100:g} cm cells; red crosses: sparse cells)",
        fontsize=10,
    )
    return png(fig)


def coverage(cov: dict[str, Any]) -> bytes | None:
    """The coverage tracker as a heatmap: rows are the first axes' combinations, columns the last axis;
    cells under min_per_cell are outlined in red."""
    axes_names = cov["axes"]
    if not axes_names or not cov["cells"]:
        return None
    plt = pyplot()
    last = axes_names[-1]
    row_keys: list[str] = []
    col_keys: list[str] = []
    for cell in cov["cells"]:
        r = " | ".join(str(cell["cell"][a]) for a in axes_names[:-1]) or "(all)"
        if r not in row_keys:
            row_keys.append(r)
        if cell["cell"][last] not in col_keys:
            col_keys.append(cell["cell"][last])
    grid = np.zeros((len(row_keys), len(col_keys)), dtype=int)
    for cell in cov["cells"]:
        r = " | ".join(str(cell["cell"][a]) for a in axes_names[:-1]) or "(all)"
        grid[row_keys.index(r), col_keys.index(cell["cell"][last])] = cell["episodes"]
    height = min(14.0, 0.28 * len(row_keys) + 1.6)
    fig, ax = plt.subplots(figsize=(min(WIDTH_IN, 3.5 + 1.1 * len(col_keys)), height))
    vmax = max(int(grid.max()), 2 * cov["min_per_cell"], 1)  # under-filled cells stay light
    im = ax.imshow(grid, cmap="Blues", aspect="auto", vmin=0, vmax=vmax)
    for i in range(grid.shape[0]):
        for j in range(grid.shape[1]):
            low = grid[i, j] < cov["min_per_cell"]
            ax.text(
                j,
                i,
                str(grid[i, j]),
                ha="center",
                va="center",
                fontsize=7,
                color=RANGE_COLOUR if low else ("white" if grid[i, j] > vmax * 0.6 else "black"),
                fontweight="bold" if low else "normal",
            )
            if low:
                ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor=RANGE_COLOUR, linewidth=1.2))
    ax.set_xticks(range(len(col_keys)), col_keys, fontsize=8)
    ax.set_yticks(range(len(row_keys)), row_keys, fontsize=7)
    ax.set_xlabel(last, fontsize=8)
    ax.set_ylabel(" | ".join(axes_names[:-1]), fontsize=8)
    from matplotlib.ticker import MaxNLocator

    fig.colorbar(im, ax=ax, label="episodes", ticks=MaxNLocator(integer=True))
    ax.set_title(f"episodes per cell (red: under min_per_cell = {cov['min_per_cell']})", fontsize=9)
    fig.tight_layout()
    return png(fig)


def quality(q: dict[str, Any]) -> bytes | None:
    """Per task variant: scores of kept and score-dropped episodes, and the filter's cut line."""
    variants = q["variants"]
    if not variants:
        return None
    plt = pyplot()
    n = len(variants)
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(WIDTH_IN, 2.8 * rows + 0.5), squeeze=False)
    bins = np.linspace(0, 1, 26)
    for ax, (name, v) in zip(axes.flat, variants.items()):
        ax.hist(
            [v["kept"], v["removed"]],
            bins=bins,
            stacked=True,
            color=["#2e86c1", "#aab7b8"],
            label=[f"kept ({len(v['kept'])})", f"dropped by score ({len(v['removed'])})"],
        )
        if v["cut"] is not None:
            ax.axvline(v["cut"], color=RANGE_COLOUR, linestyle="--", linewidth=1.2, label=f"cut {v['cut']:.3f}")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("composite quality score (0 to 1)", fontsize=8)
        ax.set_ylabel("episodes", fontsize=8)
        ax.legend(fontsize=7)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.suptitle(f"quality score distribution (filter drop_bottom {q.get('drop_bottom')})", fontsize=10)
    fig.tight_layout()
    return png(fig)


def split_distance(emd: dict[str, dict[str, list]], units: dict[str, str | None]) -> bytes | None:
    """Per key and dimension, the earth mover's distance of val and test to train."""
    if not emd:
        return None
    plt = pyplot()
    keys = sorted(emd)
    cols = min(2, len(keys))
    rows = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(WIDTH_IN, 2.6 * rows + 0.5), squeeze=False)
    for ax, key in zip(axes.flat, keys):
        for offset, split in ((-0.2, "val"), (0.2, "test")):
            values = emd[key].get(split)
            if values:
                ax.bar(
                    np.arange(len(values)) + offset,
                    [v or 0 for v in values],
                    width=0.4,
                    color=SPLIT_COLOUR[split],
                    label=split,
                )
        dims = max(len(v) for v in emd[key].values())
        ax.set_xticks(range(dims))
        ax.set_xlim(-0.7, dims - 0.3)
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("dimension", fontsize=8)
        ax.set_ylabel(f"EMD to train{' (' + units[key] + ')' if units.get(key) else ''}", fontsize=8)
        ax.legend(fontsize=7)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    fig.suptitle("split comparison: earth mover's distance of each split to train, per dimension", fontsize=10)
    fig.tight_layout()
    return png(fig)


def finding_spans(w: dict[str, Any]) -> list[tuple[float, float]]:
    """The seconds (from the episode's first control tick) a worst episode's trace shades, one
    span per finding with frames: control frames at their timestamps; a raw stream's finding
    (T106, whose frames are that stream's own samples) at those samples' times on the same clock."""
    trace = w.get("trace") or {}
    t = np.asarray(trace.get("t", []), dtype=float)
    rows = np.asarray(trace.get("frames", []))
    if not t.size or not rows.size:
        return []
    t0 = t[0]
    spans = []
    for f in w["findings"]:
        if not f.get("frames"):
            continue
        a, b = f["frames"]
        key = str(f.get("key") or "")
        if key.startswith("raw/"):
            times = (trace.get("raw_t") or {}).get(key, {})
            if str(a) not in times or str(b) not in times:
                continue  # no clock for it: listed below the figure, not shaded at a wrong time
            ta, tb = times[str(a)] - t0, times[str(b)] - t0
        else:
            ta = t[min(np.searchsorted(rows, a), len(t) - 1)] - t0
            tb = t[min(np.searchsorted(rows, b), len(t) - 1)] - t0
        spans.append((float(ta), float(max(tb, ta + 0.05))))
    return spans


def episode_trace(w: dict[str, Any], units: dict[str, str | None]) -> bytes | None:
    """A worst episode's action dimensions over time, its findings' frames shaded."""
    trace = w.get("trace")
    if not trace or not trace["keys"]:
        return None
    plt = pyplot()
    keys = sorted(trace["keys"])
    fig, axes = plt.subplots(1, len(keys), figsize=(WIDTH_IN, 2.6), squeeze=False)
    t = np.asarray(trace["t"], dtype=float)
    t0 = t[0] if t.size else 0.0
    spans = finding_spans(w)
    for ax, key in zip(axes.flat, keys):
        values = np.asarray(trace["keys"][key], dtype=float)
        for d in range(values.shape[1]):
            ax.plot(t - t0, values[:, d], linewidth=0.9, label=f"[{d}]")
        for ta, tb in spans:
            ax.axvspan(ta, tb, color=RANGE_COLOUR, alpha=0.2)
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("time (s)", fontsize=8)
        ax.set_ylabel(f"value{' (' + units[key] + ')' if units.get(key) else ''}", fontsize=8)
        ax.tick_params(labelsize=7)
        if values.shape[1] <= 8:
            ax.legend(fontsize=6, ncol=2)
    fig.suptitle(f"{w['episode']}: actions over time (shaded: frames with findings)", fontsize=10)
    fig.tight_layout()
    return png(fig)


def camera_strip(w: dict[str, Any]) -> bytes | None:
    """A worst episode's cameras: a few frames each (HDF5 image streams and videos alike) over a
    timeline of the episode with its recorded frozen (C201), black (C202) and saturated (C203)
    runs marked."""
    trace = w.get("trace") or {}
    cams = trace.get("cameras") or {}
    if not cams:
        return None
    plt = pyplot()
    from matplotlib.gridspec import GridSpec

    frames = int(w.get("frames") or 0) or (max(max(c["frames"]) for c in cams.values()) + 1)
    names = sorted(cams)
    columns = max(len(cams[n]["frames"]) for n in names)
    height = 1.25 * len(names) + 0.55
    fig = plt.figure(figsize=(WIDTH_IN, height))
    gs = GridSpec(
        2 * len(names),
        columns,
        figure=fig,
        height_ratios=[1.0, 0.22] * len(names),
        hspace=0.45,
        wspace=0.04,
        top=1 - 0.5 / height,
        bottom=0.3 / height,
        left=0.06,
        right=0.98,
    )
    for r, name in enumerate(names):
        cam = cams[name]
        for c, (i, img) in enumerate(zip(cam["frames"], cam["images"])):
            ax = fig.add_subplot(gs[2 * r, c])
            img = np.asarray(img)
            ax.imshow(
                img if img.ndim == 3 and img.shape[-1] == 3 else img.reshape(img.shape[:2]),
                cmap=None if img.ndim == 3 and img.shape[-1] == 3 else "gray",
            )
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"frame {i}", fontsize=7)
            if c == 0:
                ax.set_ylabel(name.split("/", 1)[-1], fontsize=7)
        ax = fig.add_subplot(gs[2 * r + 1, :])
        ax.set_xlim(0, max(frames, 1))
        ax.set_ylim(0, 1)
        ax.set_yticks([])
        ax.set_facecolor("#eaf2f8")
        ax.tick_params(labelsize=6, length=2, pad=1)
        runs = [
            (f["code"], f["frames"][0], f["frames"][1] + 1, *f["frames"])
            for f in w.get("findings", [])
            if f.get("code") in CAMERA_CODES and f.get("key") == name and f.get("frames")
        ]
        mark_camera_runs(ax, runs, [i + 0.5 for i in cam["frames"]], "no frozen, black or saturated frames recorded")
    ax.set_xlabel("frame", fontsize=7, labelpad=1)
    fig.suptitle(
        f"{w['episode']}: cameras (timeline: frozen, black and saturated runs)", fontsize=10, y=1 - 0.05 / height
    )
    return png(fig)


def draw(_context: Any, job: tuple[str, tuple[Any, ...]]) -> bytes | None:
    """One figure of the page: ``job`` is a drawing function's name in this module and its
    arguments (a module-level function of (context, item), as an executor maps)."""
    name, args = job
    return DRAWINGS[name](*args)


DRAWINGS = {
    f.__name__: f for f in (histogram, workspace, coverage, quality, split_distance, episode_trace, camera_strip)
}


def draw_all(jobs: list[tuple[str, tuple[Any, ...]]], run: Any = None) -> list[bytes | None]:
    """Every figure of ``jobs``, in their order: on ``run``'s workers (a ``RunOptions``) when it
    has two or more and there are two or more figures, else in this process (a worker would only
    add its start-up). The figures do not depend on one another, and a figure has the same bytes
    whichever process draws it. A figure whose worker failed is drawn again here, so that its
    error is the one drawing it in this process gives."""
    workers = min(getattr(run, "workers", 0) or 0, len(jobs))
    if workers < 2:
        return [draw(None, job) for job in jobs]
    from democli.executors import Failure, get_executor

    out: list[bytes | None] = [None] * len(jobs)
    with get_executor(run.executor, workers, run.limits, run.ray_address) as executor:
        for index, result in executor.map(draw, jobs):
            out[index] = draw(None, jobs[index]) if isinstance(result, Failure) else result
    return out
