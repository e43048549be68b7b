"""Episode files of a raw folder that are symbolic links leading outside it (F108).

``open_input`` leaves such a file out of the run unless ``--follow-symlinks``; a stage that
reads a raw folder reports each one, so a link is never dropped without a word. (A version's
links are refused later, in ``pipeline.run_map``, as the stage's read failure.)
"""

from __future__ import annotations

from democli.stages.base import link_message as link_message
from democli.stages.base import outside_link_findings as outside_link_findings
