"""What ``democli report`` and ``democli show`` present (docs/report.md); their runners are
``pipeline/report.py`` and ``pipeline/show.py``, which only read the version and fold it:

- ``accumulate``: the report's mergeable partials (histograms, workspace occupancy, EMD).
- ``document``: the report's document (every figure's numbers, its JSON) from the folded parts.
- ``figures`` and ``html``: the document drawn with matplotlib, as one self-contained page.
- ``show``: one episode drawn as a contact sheet or a playback.

matplotlib is an optional dependency (the ``report`` extra); it is imported only by the
functions that draw, never when the CLI starts.
"""

from __future__ import annotations

# The camera-content runs a camera timeline marks (show's contact sheet and playback, the
# report's worst-episode strips): code -> (label, colour).
CAMERA_CODES = {"C201": ("frozen", "#2e86c1"), "C202": ("black/blank", "#17202a"), "C203": ("saturated", "#f1c40f")}


def mark_camera_runs(ax, runs, ticks, empty: str) -> None:
    """A camera timeline's marks, for show and report alike: each ``(code, x0, x1, first, last)`` run
    as a coloured span labelled with its code and frames, a tick at each drawn frame, and ``empty``
    when there is no run."""
    for code, x0, x1, a, b in runs:
        label, colour = CAMERA_CODES[code]
        ax.axvspan(x0, x1, color=colour, lw=0)
        ax.text(x0, 1.05, f"{code} {label}: frames {a}-{b}", fontsize=6, color="#2c3e50", va="bottom", clip_on=False)
    for x in ticks:
        ax.axvline(x, color="#7f8c8d", linewidth=0.6, ymax=0.35)
    if not runs:
        ax.text(0.995, 0.5, empty, transform=ax.transAxes, ha="right", va="center", fontsize=6, color="#7f8c8d")


def pyplot():
    """matplotlib's pyplot on the Agg backend (no display needed), or a usage error naming the extra."""
    try:
        import matplotlib
    except ImportError:
        from democli.errors import UsageError

        raise UsageError(
            "drawing the report needs matplotlib, which is not installed", hint="pip install 'democli[report]'"
        ) from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt
