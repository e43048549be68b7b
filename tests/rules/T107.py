"""T107: a 4 s hold with no motion and no command."""

FAULT = "idle_pause"
