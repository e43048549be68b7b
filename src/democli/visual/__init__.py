"""Figures of a version and of one episode: the report's accumulators, matplotlib figures,
the self-contained HTML page and the episode viewer (docs/report.md).

matplotlib is an optional dependency (the ``report`` extra); it is imported only by the
functions that draw, never when the CLI starts.
"""

from __future__ import annotations

# The camera-content runs a camera timeline marks (show's contact sheet and playback, the
# report's worst-episode strips): code -> (label, colour).
CAMERA_CODES = {"C201": ("frozen", "#2e86c1"), "C202": ("black/blank", "#17202a"), "C203": ("saturated", "#f1c40f")}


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
