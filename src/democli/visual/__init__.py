"""Figures of a version and of one episode: the report's accumulators, matplotlib figures,
the self-contained HTML page and the episode viewer (docs/report.md).

matplotlib is an optional dependency (the ``report`` extra); it is imported only by the
functions that draw, never when the CLI starts.
"""

from __future__ import annotations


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
