"""Machine proposals: success and sub-task segments from an episode's own signals.

Segments follow the pick-and-place pattern of four labels in order (reach, grasp,
transport, place by default): reach ends when the gripper closes; between closing and
reopening the hand makes three or more strokes (lift, transport — maybe in pieces —,
descend), each a speed peak with the hand nearly still between them, as teleoperators
move from one intention to the next. Grasp ends at the speed minimum after the first
stroke, transport at the minimum before the last. Speed is taken as displacement over
±1 frame, so a waypoint's minimum lands on its nearest frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np

PEAK_SHARE = 0.3  # a stroke's peak reaches this share of the fastest one between close and open
DIP_SHARE = 0.5  # strokes are apart when the speed between them dips under this share of the lower peak
SPEED_WINDOW_S = 0.2


def gripper_events(gripper: np.ndarray) -> tuple[int | None, int | None]:
    """(first closed frame, first open frame after it); 1 is open, as the contract's binary gripper."""
    closed = np.asarray(gripper, dtype=np.float64).reshape(len(gripper), -1)[:, 0] < 0.5
    if not closed.any():
        return None, None
    c = int(np.argmax(closed))
    after = np.flatnonzero(~closed[c:])
    return c, (c + int(after[0]) if after.size else None)


def strokes(v: np.ndarray) -> list[int]:
    """Frames of the speed peaks of separate strokes, in order."""
    if len(v) < 3 or not np.isfinite(v).all() or v.max() <= 0:
        return []
    floor = PEAK_SHARE * v.max()
    peaks = [i for i in range(1, len(v) - 1) if v[i] >= v[i - 1] and v[i] > v[i + 1] and v[i] >= floor]
    merged: list[int] = []
    for p in peaks:
        if merged:
            q = merged[-1]
            if v[q : p + 1].min() >= DIP_SHARE * min(v[q], v[p]):  # no real stop between: one stroke
                if v[p] > v[q]:
                    merged[-1] = p
                continue
        merged.append(p)
    return merged


def segment(
    t: np.ndarray, position: np.ndarray, gripper: np.ndarray, labels: tuple[str, ...]
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Proposed segments (inclusive frames covering the episode) and the evidence behind them."""
    from democli.checks.smoothing import speed

    n = len(t)
    evidence: dict[str, Any] = {}
    if len(labels) != 4:
        return [], {"reason": f"auto segments four sub-tasks; the contract lists {len(labels)}"}
    c, o = gripper_events(gripper)
    evidence.update({"close_frame": c, "open_frame": o})
    if c is None or o is None:
        return [], {**evidence, "reason": "the gripper does not close and reopen"}
    v = speed(t, position, window_s=SPEED_WINDOW_S)
    window = v[c:o]
    peaks = strokes(window)
    evidence["strokes"] = len(peaks)
    if len(peaks) < 3:
        return [], {
            **evidence,
            "reason": f"{len(peaks)} strokes between close and open; expected lift, transport and descend",
        }
    b1 = c + peaks[0] + int(np.argmin(window[peaks[0] : peaks[1] + 1]))
    b2 = c + peaks[-2] + int(np.argmin(window[peaks[-2] : peaks[-1] + 1]))
    starts = [0, c, b1, b2]
    ends = [c - 1, b1 - 1, b2 - 1, n - 1]
    if not all(0 <= a <= b for a, b in zip(starts, ends)):
        return [], {**evidence, "reason": "boundaries out of order"}
    return [{"label": lab, "start": int(a), "end": int(b)} for lab, a, b in zip(labels, starts, ends)], evidence


def success(
    criterion,
    t: np.ndarray,
    gripper: np.ndarray | None,
    region_position: np.ndarray | None,
    load: tuple[np.ndarray, np.ndarray] | None,
    segments: list[dict[str, Any]],
) -> tuple[bool | None, dict]:
    """The contract's criterion on one episode: False when a test fails, None when none fails but
    one cannot be judged from the data, True when every test passes."""
    tests: dict[str, bool | None] = {}
    if criterion.open_at_end:
        if gripper is None:
            tests["released"] = None
        else:
            c, _ = gripper_events(gripper)
            tests["released"] = c is not None and float(np.ravel(gripper[-1])[0]) >= 0.5
    if criterion.region is not None:
        _ref, lo, hi = criterion.region
        if region_position is None or not len(region_position):
            tests["in_region"] = None
        else:
            last = np.asarray(region_position[-1], dtype=np.float64)
            tests["in_region"] = bool(np.all(last >= np.array(lo)) and np.all(last <= np.array(hi)))
    if criterion.load is not None:
        tests["held"] = _held(criterion.load[2], t, load, segments)
    values = list(tests.values())
    verdict = False if False in values else None if None in values or not values else True
    return verdict, tests


def _held(minimum: float, t: np.ndarray, load, segments) -> bool | None:
    """Load on the wrist late in transport differs from the empty hand's during reach by ``minimum``:
    an object dropped or never picked up leaves the hand empty when it should be carried."""
    if load is None or len(segments) != 4:
        return None
    lt, lv = load
    reach, transport = segments[0], segments[2]
    base = lv[(lt >= t[reach["start"]]) & (lt <= t[reach["end"]])]
    a = transport["start"] + (3 * (transport["end"] - transport["start"])) // 4
    late = lv[(lt >= t[a]) & (lt <= t[transport["end"]])]
    if not base.size or not late.size:
        return None
    return bool(abs(float(np.median(late)) - float(np.median(base))) >= minimum)
