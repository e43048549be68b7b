"""T104: an episode of 1.5 s."""

FAULT = "duration"
