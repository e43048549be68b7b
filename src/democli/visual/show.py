"""One episode on screen: a contact sheet of its cameras with each camera's timeline (frozen,
black and saturated stretches marked), the end-effector path in 3-D with the findings at their
frames, every action dimension over time; or the same as an MP4 playback whose plots advance
with the frames.

Cameras are read when drawn — the contact sheet's few frames, the playback's frames a batch at a
time — from HDF5 image streams and video-backed cameras (LeRobot MP4s) alike, so memory does
not grow with the episode. The camera timeline marks the C201 (frozen), C202 (black or blank)
and C203 (saturated) runs the version's reports recorded, and those the rules find when run
here on every frame of this one episode (``--deep``'s level: show decodes the cameras anyway).
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from democli.checks.view import EpisodeView
from democli.visual import CAMERA_CODES, mark_camera_runs, pyplot

DPI = 100
SHEET_IN = (14.0, 10.0)  # the PNG: 1400 x 1000 pixels
VIDEO_IN = (12.8, 7.2)  # the MP4: 1280 x 720 pixels (even, as yuv420p needs)
SHEET_COLUMNS = 8  # camera frames across the contact sheet
FINDING_COLOUR = "#c0392b"
BATCH = 16  # playback: frames read per step


class Frames:
    """One camera's frames, read when drawn: never the whole episode at once."""

    def __init__(self, episode, path: str, frames: int):
        self.episode, self.path, self.frames = episode, path, frames
        self.error: str | None = None

    def pick(self, indices) -> np.ndarray | None:
        """The frames at ``indices``, or None (and ``error`` set) when they cannot be read."""
        try:
            return np.asarray(self.episode.read_frames(self.path, [int(i) for i in indices]))
        except MemoryError:
            raise
        except Exception as exc:  # a corrupt video or chunk: drawn as a note, not a traceback
            self.error = f"{type(exc).__name__}: {exc}"
            return None

    def rows(self, rows: list[int]):
        """The frames at ``rows`` (sorted), read a batch at a time; None for each row past a read error."""
        wanted = iter(rows)
        nxt = next(wanted, None)
        start = 0
        try:
            for batch in self.episode.iter_frames(self.path, BATCH):
                while nxt is not None and nxt < start + len(batch):
                    yield batch[nxt - start]
                    nxt = next(wanted, None)
                start += len(batch)
                if nxt is None:
                    return
        except MemoryError:
            raise
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"
        while nxt is not None:
            yield None
            nxt = next(wanted, None)


def thumbnails(view: EpisodeView, count: int = 6, height: int = 60) -> dict[str, dict[str, Any]]:
    """A few frames of each camera, spread over the episode and shrunk by striding to about
    ``height`` pixels: the report's camera strip of a worst episode. A camera whose frames cannot
    be read is left out (its C101 or F105 finding says why)."""
    frames = int(view.frames or 0)
    out: dict[str, dict[str, Any]] = {}
    if not frames:
        return out
    picks = np.unique(np.linspace(0, frames - 1, min(frames, count)).round().astype(int))
    for path, cam in load(view)["cameras"].items():
        shown = cam.pick(picks)
        if shown is None:
            continue
        step = max(1, shown.shape[1] // height)
        out[path] = {"frames": picks.tolist(), "images": np.ascontiguousarray(shown[:, ::step, ::step])}
    return out


def camera_findings(view: EpisodeView, findings: list[dict]) -> list[dict]:
    """The camera-content findings to mark: C201-C203 as recorded in ``findings``, plus what those
    rules find on every frame of this episode now (the contract's ``rules:`` severities apply)."""
    from democli.checks import REGISTRY, EpisodeView as View, Selection

    deep = View(view.episode, view.contract, deep=True)
    selection = Selection(overrides=dict(getattr(view.contract, "rules", {}) or {}))
    live = []
    for code in sorted(CAMERA_CODES):
        for hit in REGISTRY[code].func(deep):
            live.append(REGISTRY[code].finding(hit.message, episode=view.id, key=hit.key, frames=hit.frames))
    out: dict[tuple, dict] = {}
    for f in [*findings, *selection.keep(live)]:
        if f.get("code") in CAMERA_CODES and f.get("frames"):
            out.setdefault((f["code"], f.get("key"), tuple(f["frames"])), f)
    return [out[k] for k in sorted(out)]


def load(view: EpisodeView) -> dict[str, Any]:
    """Everything drawn, read once: cameras, timestamps, the first end-effector position, actions."""
    frames = int(view.frames or 0)
    ts = view.timestamps
    t = ts - ts[0] if ts is not None and len(ts) == frames and frames else np.arange(frames) / view.contract.control_hz
    cameras = {}
    for path in view.episode.paths("observations"):
        info = view.episode.arrays[path]
        if view.is_image(path) and view.length_ok(path) and len(info.frame_shape) in (2, 3):
            cameras[path] = Frames(view.episode, path, frames)
    actions = {}
    units = {}
    for path, spec in view.value_keys():
        if path.startswith("actions/"):
            arr = view.values(path)
            if arr is not None:
                actions[path] = arr
                units[path] = spec.units if spec is not None else None
    positions = [p for _k, p in view.positions() if p.shape[1] == 3]
    metadata, _ = view.metadata
    # A raw stream's findings (T106) count the stream's own samples: their times come from its clock.
    t0 = float(ts[0]) if ts is not None and len(ts) else 0.0
    raw_t = {}
    for stream in view.episode.raw_streams():
        rts = view.read(f"raw/{stream}/timestamps") if f"raw/{stream}/timestamps" in view.episode.arrays else None
        if rts is not None and rts.ndim == 1 and len(rts):
            raw_t[f"raw/{stream}"] = np.asarray(rts, dtype=float) - t0
    return {
        "id": view.id,
        "frames": frames,
        "t": np.asarray(t, dtype=float),
        "cameras": cameras,
        "actions": actions,
        "units": units,
        "position": positions[0] if positions else None,
        "metadata": metadata or {},
        "hz": view.contract.control_hz,
        "raw_t": raw_t,
        "camera_findings": [],
    }


def span(data: dict[str, Any], f: dict) -> tuple[int, int]:
    """A finding's control frames [a, b]: its own frames, or, for a raw stream's finding (whose
    frames are that stream's samples), the control frames at those samples' times."""
    t = data["t"]
    a, b = (int(x) for x in f["frames"])
    raw = data.get("raw_t", {}).get(f.get("key") or "")
    if raw is not None and len(t):
        ta, tb = raw[min(max(a, 0), len(raw) - 1)], raw[min(max(b, 0), len(raw) - 1)]
        a, b = (int(np.searchsorted(t, x, side="right")) - 1 for x in (ta, tb))
    return tuple(min(max(x, 0), len(t) - 1) for x in (a, b))  # type: ignore[return-value]


def _as_rgb(frame: np.ndarray) -> tuple[np.ndarray, str | None]:
    if frame.ndim == 3 and frame.shape[-1] in (3, 4):
        return frame[..., :3], None
    return frame.reshape(frame.shape[:2]), "gray"


def _title(data: dict[str, Any]) -> str:
    md = data["metadata"]
    facts = ", ".join(f"{k} {md[k]}" for k in ("task_variant", "operator_id", "object_id", "success") if k in md)
    return f"{data['id']} ({data['frames']} frames, {data['t'][-1] if data['frames'] else 0:.1f} s)  {facts}"


def _trajectory(ax, data: dict[str, Any], findings: list[dict]) -> None:
    pos = data["position"]
    if pos is None:
        ax.text2D(0.5, 0.5, "no 3-D end-effector position in the contract", ha="center", transform=ax.transAxes)
        return
    finite = np.isfinite(pos).all(axis=1)
    p = np.where(finite[:, None], pos, np.nan)
    ax.plot(p[:, 0], p[:, 1], p[:, 2], color="#aab7b8", linewidth=0.8)
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=data["t"], cmap="viridis", s=4)
    ax.scatter(*p[0], color="#27ae60", s=30, marker="o", label="start")
    ax.scatter(*p[-1], color="#2c3e50", s=30, marker="s", label="end")
    marked = False
    for f in findings:
        if f.get("frames"):
            a, b = span(data, f)
            seg = p[a : b + 1]
            ax.scatter(
                seg[:, 0],
                seg[:, 1],
                seg[:, 2],
                color=FINDING_COLOUR,
                s=18,
                marker="x",
                label=None if marked else "findings",
            )
            ax.text(*p[a], f["code"], color=FINDING_COLOUR, fontsize=7)
            marked = True
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.set_zlabel("z (m)", fontsize=8)
    ax.tick_params(labelsize=6)
    ax.set_title("end-effector path (colour: time)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")


def _actions(axes, data: dict[str, Any], findings: list[dict]) -> list:
    t = data["t"]
    cursors = []
    for ax, (path, arr) in zip(axes, sorted(data["actions"].items())):
        for d in range(arr.shape[1]):
            ax.plot(t, arr[:, d], linewidth=0.9, label=f"[{d}]")
        for f in findings:
            if f.get("frames") and (f.get("key") in (None, path) or not str(f.get("key", "")).startswith("actions/")):
                a, b = span(data, f)
                ax.axvspan(t[a], max(t[b], t[a] + 0.5 / data["hz"]), color=FINDING_COLOUR, alpha=0.18)
        units = data["units"].get(path)
        ax.set_ylabel(f"{path.split('/', 1)[1]}{' (' + units + ')' if units else ''}", fontsize=8)
        ax.tick_params(labelsize=7)
        if arr.shape[1] <= 8:
            ax.legend(fontsize=6, ncol=4, loc="upper right")
        cursors.append(ax.axvline(t[0] if len(t) else 0, color="#2c3e50", linewidth=1))
    if axes:
        axes[-1].set_xlabel("time (s)", fontsize=8)
        axes[0].set_title("actions over time (shaded: frames with findings)", fontsize=9)
    return cursors


def camera_segments(data: dict[str, Any], cam: str) -> list[tuple[str, int, int]]:
    """(code, first, last) of the camera-content runs marked on ``cam``'s timeline."""
    return sorted(
        (f["code"], int(f["frames"][0]), int(f["frames"][1]))
        for f in data.get("camera_findings", [])
        if f.get("key") == cam and f.get("frames")
    )


def camera_timeline(ax, data: dict[str, Any], cam: str, picks=(), cursor: bool = False):
    """A strip over the episode's time: frozen, black and saturated runs of ``cam`` as coloured
    spans (from the frame's start to the next one's), the contact sheet's frames as ticks; with
    ``cursor`` a line the playback moves. Returns the cursor (or None)."""
    t = data["t"]
    step = 1.0 / data["hz"]
    end = (t[-1] if len(t) else 0.0) + step
    ax.set_xlim(0.0, end)
    ax.set_ylim(0, 1)
    ax.set_yticks([])
    ax.tick_params(labelsize=6, length=2, pad=1)
    runs = [
        (code, t[a], (t[b + 1] if b + 1 < len(t) else t[b] + step), a, b) for code, a, b in camera_segments(data, cam)
    ]
    mark_camera_runs(ax, runs, [t[int(i)] for i in picks], "no frozen, black or saturated frames")
    ax.set_facecolor("#eaf2f8")
    return ax.axvline(t[0] if len(t) else 0.0, color="#e67e22", linewidth=1.2) if cursor else None


def contact_sheet(data: dict[str, Any], findings: list[dict], out: Path) -> None:
    plt = pyplot()
    from matplotlib.gridspec import GridSpec

    fig = plt.figure(figsize=SHEET_IN, dpi=DPI)
    cams = sorted(data["cameras"])
    n_act = max(1, len(data["actions"]))
    top = max(1, len(cams))
    gs = GridSpec(
        top + 1,
        1,
        figure=fig,
        height_ratios=[1.0] * top + [2.6 * max(1, top) / 2 + 1.2],
        left=0.05,
        right=0.98,
        top=0.93,
        bottom=0.06,
        hspace=0.35,
    )
    frames = data["frames"]
    picks = np.unique(np.linspace(0, max(frames - 1, 0), SHEET_COLUMNS).round().astype(int)) if frames else []
    for row, cam in enumerate(cams):
        sub = gs[row].subgridspec(2, SHEET_COLUMNS, wspace=0.05, hspace=0.05, height_ratios=[1.0, 0.22])
        shown = data["cameras"][cam].pick(picks) if len(picks) else None
        if shown is None:
            ax = fig.add_subplot(sub[0, :])
            ax.axis("off")
            ax.text(0.5, 0.5, f"{cam}: {data['cameras'][cam].error or 'no frames'}", ha="center", fontsize=8)
        for col, i in enumerate(picks if shown is not None else []):
            ax = fig.add_subplot(sub[0, col])
            img, cmap = _as_rgb(shown[col])
            ax.imshow(img, cmap=cmap)
            ax.set_xticks([])
            ax.set_yticks([])
            hit = any(f.get("frames") and span(data, f)[0] <= i <= span(data, f)[1] for f in findings)
            ax.set_title(f"frame {i}, {data['t'][i]:.1f} s", fontsize=7, color=FINDING_COLOUR if hit else "black")
            if col == 0:
                ax.set_ylabel(cam.split("/", 1)[1], fontsize=8)
        camera_timeline(fig.add_subplot(sub[1, :]), data, cam, picks)
    bottom = gs[top].subgridspec(n_act, 2, width_ratios=[1, 1.5], wspace=0.18, hspace=0.15)
    ax3 = fig.add_subplot(bottom[:, 0], projection="3d")
    _trajectory(ax3, data, findings)
    act_axes = [fig.add_subplot(bottom[i, 1]) for i in range(len(data["actions"]))]
    for ax in act_axes[1:]:
        ax.sharex(act_axes[0])
    cursors = _actions(act_axes, data, findings)
    for c in cursors:
        c.set_visible(False)
    fig.suptitle(_title(data), fontsize=11)
    codes = "; ".join(
        f"{f['code']} {f['severity']}" + (f" frames {f['frames'][0]}-{f['frames'][1]}" if f.get("frames") else "")
        for f in findings[:12]
    ) + ("; ..." if len(findings) > 12 else "")
    fig.text(
        0.05,
        0.015,
        f"findings: {codes}" if codes else "no findings",
        fontsize=8,
        color=FINDING_COLOUR if codes else "black",
    )
    fig.savefig(out, format="png", dpi=DPI, metadata={"Software": None})
    plt.close(fig)


def _av():
    try:
        import av
    except ImportError:
        from democli.errors import UsageError

        raise UsageError(
            "an .mp4 playback needs PyAV, which is not installed",
            hint="pip install 'democli[video]', or write a picture: -o EPISODE.png",
        ) from None
    return av


def playback(data: dict[str, Any], findings: list[dict], out: Path, every: int = 1) -> int:
    """Write the MP4 at the control rate divided by ``every``; returns the number of video frames."""
    av = _av()
    plt = pyplot()
    from matplotlib.gridspec import GridSpec

    fig = plt.figure(figsize=VIDEO_IN, dpi=DPI)
    cams = sorted(data["cameras"])
    n_act = max(1, len(data["actions"]))
    timeline_cursors: list = []
    gs = GridSpec(
        max(1, len(cams)),
        3,
        figure=fig,
        width_ratios=[0.8, 1.3, 1.6],
        left=0.04,
        right=0.98,
        top=0.9,
        bottom=0.08,
        wspace=0.35,
    )
    rows = list(range(0, data["frames"], every))
    images = []
    for row, cam in enumerate(cams):
        sub = gs[row, 0].subgridspec(2, 1, hspace=0.08, height_ratios=[1.0, 0.16])
        ax = fig.add_subplot(sub[0])
        frames = data["cameras"][cam].rows(rows)
        first = next(frames, None) if rows else None
        info = data["cameras"][cam]
        blank = np.zeros(info.episode.arrays[cam].frame_shape, dtype=np.uint8)
        img, cmap = _as_rgb(first if first is not None else blank)
        images.append((cam, ax.imshow(img, cmap=cmap, vmin=0, vmax=255), frames, first, blank))
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(cam.split("/", 1)[1], fontsize=8)
        timeline_cursors.append(camera_timeline(fig.add_subplot(sub[1]), data, cam, cursor=True))
    ax3 = fig.add_subplot(gs[:, 1], projection="3d")
    _trajectory(ax3, data, findings)
    marker = None
    if data["position"] is not None:
        p0 = data["position"][0]
        (marker,) = ax3.plot([p0[0]], [p0[1]], [p0[2]], marker="o", color="#e67e22", markersize=8)
    right = gs[:, 2].subgridspec(n_act, 1, hspace=0.15)
    act_axes = [fig.add_subplot(right[i]) for i in range(len(data["actions"]))]
    cursors = _actions(act_axes, data, findings)
    fig.suptitle(_title(data), fontsize=10)
    clock = fig.text(0.04, 0.02, "", fontsize=9)
    rate = Fraction(data["hz"] / every).limit_denominator(1000)
    width, height = int(VIDEO_IN[0] * DPI), int(VIDEO_IN[1] * DPI)
    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    with av.open(str(out), mode="w", format="mp4") as container:
        stream = container.add_stream(codec, rate=rate)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for n, i in enumerate(rows):
            for _cam, artist, frames, first, blank in images:
                frame = first if n == 0 else next(frames, None)
                artist.set_data(_as_rgb(frame if frame is not None else blank)[0])
            for c in timeline_cursors:
                c.set_xdata([data["t"][i], data["t"][i]])
            if marker is not None:
                p = data["position"][i]
                marker.set_data_3d([p[0]], [p[1]], [p[2]])
            for c in cursors:
                c.set_xdata([data["t"][i], data["t"][i]])
            hits = sorted({f["code"] for f in findings if f.get("frames") and f["frames"][0] <= i <= f["frames"][1]})
            clock.set_text(
                f"frame {i}  t = {data['t'][i]:.2f} s" + (f"   findings here: {', '.join(hits)}" if hits else "")
            )
            clock.set_color(FINDING_COLOUR if hits else "black")
            fig.canvas.draw()
            rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    plt.close(fig)
    return len(rows)
