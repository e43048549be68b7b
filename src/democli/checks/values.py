"""V1xx per episode, V2xx dataset level: the numbers themselves."""

from __future__ import annotations

from typing import TYPE_CHECKING

from democli.checks.base import Finding, Hit, dataset_rule, frames_text, rule, run_hits
from democli.checks.view import EpisodeView

if TYPE_CHECKING:
    import numpy as np

QUATERNION_WARN = 0.01  # |norm - 1| above this: denormalised (repairable by clean)
QUATERNION_ERROR = 0.1  # above this: not a rotation any more


@rule("V101", "values.nan_inf", "error")
def nan_inf(view: EpisodeView):
    """NaN or infinite values in the timestamps or a numeric observation or action key.

    One NaN in an action poisons every gradient of the batch that holds it. Reported per
    contiguous run of frames.
    """
    import numpy as np

    arrays = [("timestamps", None if view.timestamps is None else view.timestamps[:, None])]
    arrays += [(p, view.values(p)) for p, _ in view.value_keys()]
    for path, arr in arrays:
        if arr is None or arr.dtype.kind != "f":
            continue
        bad = ~np.isfinite(arr)
        per_frame = bad.any(axis=1)

        def describe(a: int, b: int, bad=bad, path=path, arr=arr) -> str:
            n = int(bad[a : b + 1].sum())
            kind = "NaN" if np.isnan(arr[a : b + 1][bad[a : b + 1]]).all() else "NaN/Inf"
            return f"{n} {kind} values in {path} at {frames_text(a, b)}"

        yield from run_hits(path, per_frame, describe)


def _ranged(view: EpisodeView, continuous_only: bool = False):
    """(path, spec, values, low, high) of the non-empty keys the contract gives a range; low and
    high are per flattened dimension (a per-dimension range repeats along the leading axes)."""
    for path, spec in view.value_keys():
        if spec is None or spec.range is None or (continuous_only and spec.kind != "continuous"):
            continue
        arr = view.values(path)
        if arr is None or not len(arr):
            continue
        key = f"bounds:{path}"  # V102 and V103 both ask: built once per episode
        if key not in view.memo:
            view.memo[key] = spec.bounds(arr.shape[1])
        yield path, spec, arr, *view.memo[key]


def _bounds_text(spec, lo, hi, dims) -> str:
    if spec.ranges is None:
        return f"[{spec.range[0]:g}, {spec.range[1]:g}]"
    return ", ".join(f"[{lo[d]:g}, {hi[d]:g}]" for d in dims) + (" (its per-dimension range)")


@rule("V102", "values.out_of_range", "error")
def out_of_range(view: EpisodeView):
    """Values outside the contract's ``range`` for the key (one ``[low, high]``, or one per dimension).

    Joint positions past their limits or normalised actions beyond [-1, 1] mean a wrong
    unit, a wrong scale or a sensor glitch. NaN is V101's, not counted here.
    """
    import numpy as np

    for path, spec, arr, lo, hi in _ranged(view):
        with np.errstate(invalid="ignore"):
            outside = (arr < lo) | (arr > hi)
        per_frame = outside.any(axis=1)

        def describe(a: int, b: int, arr=arr, outside=outside, path=path, lo=lo, hi=hi, spec=spec) -> str:
            seg = np.where(outside[a : b + 1], arr[a : b + 1], np.nan)
            dims = sorted(set(np.nonzero(outside[a : b + 1])[1].tolist()))
            worst = float(np.nanmax(np.abs(seg)))
            return (
                f"values outside {_bounds_text(spec, lo, hi, dims)} in {path} at {frames_text(a, b)} "
                f"(dimension {', '.join(map(str, dims))}; largest magnitude {worst:.4g})"
            )

        yield from run_hits(path, per_frame, describe)


@rule("V103", "values.saturation", "warning")
def saturation(view: EpisodeView):
    """A continuous key sits at a bound of its range for more than ``quality.saturation_fraction``
    of an episode's samples in some dimension: the signal was clipped.

    With a per-dimension ``range`` each dimension is judged against its own bounds.
    A teleoperation device at its limit, or a controller clamping commands, hides the
    operator's intent. Binary and discrete keys (grippers) are never "saturated".
    """
    import numpy as np

    for path, spec, arr, lo, hi in _ranged(view, continuous_only=True):
        tol = 1e-6 * (hi - lo)
        with np.errstate(invalid="ignore"):
            at_bound = (np.abs(arr - lo) <= tol) | (np.abs(arr - hi) <= tol)
        share = np.count_nonzero(at_bound, axis=0) / len(arr)  # at_bound.mean(axis=0), bit for bit
        dims = np.flatnonzero(share > view.contract.saturation_fraction)
        if dims.size:
            worst = int(dims[np.argmax(share[dims])])
            label = f" ({spec.names[worst]})" if spec.names and arr.shape[1] == len(spec.names) else ""
            yield Hit(
                path,
                f"{path} is at a range bound in {share[worst]:.0%} of frames in dimension {worst}{label} "
                f"(dimensions {', '.join(map(str, dims.tolist()))} over "
                f"{view.contract.saturation_fraction:.0%}): clipped",
            )


def _quaternion_deviation(view: EpisodeView):
    import numpy as np

    for path, spec in view.value_keys():
        if spec is None or spec.quaternion is None:
            continue
        arr = view.values(path)
        if arr is None:
            continue
        q = arr[:, spec.quaternion.start : spec.quaternion.stop]
        with np.errstate(invalid="ignore"):
            dev = np.abs(np.linalg.norm(q, axis=1) - 1.0)
        yield path, np.where(np.isfinite(dev), dev, 0.0)


def _describe_norm(path: str, dev: np.ndarray):
    def describe(a: int, b: int) -> str:
        worst = float(dev[a : b + 1].max())
        return f"quaternion norm of {path} off 1 by up to {worst:.3g} at {frames_text(a, b)}"

    return describe


@rule("V104", "values.quaternion_denormalized", "warning")
def quaternion_denormalized(view: EpisodeView):
    """A quaternion's norm is off 1 by more than 0.01 but at most 0.1.

    Small drift from integrating or from float16 storage; ``clean --repair quaternions``
    renormalises it safely and records by how much.
    """
    for path, dev in _quaternion_deviation(view):
        yield from run_hits(path, (dev > QUATERNION_WARN) & (dev <= QUATERNION_ERROR), _describe_norm(path, dev))


@rule("V105", "values.quaternion_invalid", "error")
def quaternion_invalid(view: EpisodeView):
    """A quaternion's norm is off 1 by more than 0.1 (or is zero): it is not a rotation.

    Usually the components were written in the wrong order or mixed with positions;
    renormalising would hide the bug, so clean drops the episode instead.
    """
    for path, dev in _quaternion_deviation(view):
        yield from run_hits(path, dev > QUATERNION_ERROR, _describe_norm(path, dev))


def _constant_merge(merged, partial):
    """Per key: elementwise min and max and the frame count; a key whose width differs between
    episodes (a schema finding) is dropped whichever episode comes first."""
    import numpy as np

    merged = {} if merged is None else merged
    for path, (lo, hi, frames) in partial.items():
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        if path not in merged:
            merged[path] = [lo, hi, frames]
        elif merged[path] is not None:
            have = merged[path]
            if have[0].shape != lo.shape:
                merged[path] = None
            else:
                have[0], have[1], have[2] = np.fmin(have[0], lo), np.fmax(have[1], hi), have[2] + frames
    return merged


def _constant_finish(merged, contract, severity):
    import numpy as np

    for path, acc in sorted((merged or {}).items()):
        if acc is None:
            continue
        lo, hi, frames = acc
        if frames < 2:
            continue
        for dim in np.flatnonzero(lo == hi).tolist():
            yield Finding(
                "V201",
                severity,
                None,
                path,
                None,
                f"dimension {dim} of {path} is {lo[dim]:.6g} in every frame of every episode "
                f"({frames} frames): it carries no information",
            )


@dataset_rule("V201", "values.constant_dimension", "warning", merge=_constant_merge, finish=_constant_finish)
def constant_dimension(view: EpisodeView):
    """A dimension of a key never varies across the whole dataset.

    A disconnected sensor, a placeholder camera slot or an unused action axis looks
    healthy in every single episode; only the dataset shows it. Its zero variance also
    breaks mean/std normalisation. Judged across the dataset, never one episode.
    """
    import numpy as np

    partial = {}
    for path, _spec in view.value_keys():
        arr = view.values(path)
        if arr is None or len(arr) == 0:
            continue
        # What nanmin/nanmax compute, without their all-NaN warning (that column is V101's)
        # and the cost of silencing it on every key of every episode.
        lo, hi = np.fmin.reduce(arr, axis=0), np.fmax.reduce(arr, axis=0)
        partial[path] = (lo.tolist(), hi.tolist(), int(len(arr)))
    return partial


@rule("V106", "values.degenerate_action", "error")
def degenerate_action(view: EpisodeView):
    """A continuous action key holds no command: every component is identical in every frame.

    Either the whole vector never changes through the episode (a frozen command), or all its
    components are one number repeated (a scalar broadcast into the vector); both are
    generator or logging bugs seen in generated demonstrations, and a policy trained on
    them learns nothing. Binary and discrete keys (a gripper that stays open) are exempt.
    """
    import numpy as np

    for path, spec in view.value_keys():
        if not path.startswith("actions/") or (spec is not None and spec.kind != "continuous"):
            continue
        arr = view.values(path)
        if arr is None or len(arr) < 2 or not np.isfinite(arr).all():
            continue  # NaN is V101's
        if (arr == arr[0]).all():
            yield Hit(
                path,
                f"{path} is {_vector_text(arr[0])} in every one of its {len(arr)} frames: a frozen command",
                (0, len(arr) - 1),
            )
        elif arr.shape[1] > 1 and (arr == arr[:, :1]).all():
            yield Hit(
                path,
                f"every component of {path} is the same number in each of its {len(arr)} frames "
                f"({arr.shape[1]} copies of one value): a scalar broadcast into the vector",
                (0, len(arr) - 1),
            )


def _vector_text(v) -> str:
    shown = ", ".join(f"{x:.4g}" for x in v[:8])
    return f"[{shown}{', ...' if len(v) > 8 else ''}]"


def _duplicate_partial_merge(merged, partial):
    """Per key: the pairs of dimensions equal in every episode so far, the dimensions that
    varied somewhere, the width; a key whose width differs between episodes is dropped."""
    merged = {} if merged is None else merged
    for path, (pairs, varying, width) in partial.items():
        pairs, varying = {tuple(p) for p in pairs}, set(varying)
        if path not in merged:
            merged[path] = [pairs, varying, width]
        elif merged[path] is not None:
            have = merged[path]
            if have[2] != width:
                merged[path] = None
            else:
                have[0] &= pairs
                have[1] |= varying
    return merged


def _duplicate_finish(merged, contract, severity):
    for path, acc in sorted((merged or {}).items()):
        if acc is None:
            continue
        pairs, varying, _width = acc
        groups: dict[int, list[int]] = {}
        for i, j in sorted(pairs):
            if i in varying or j in varying:
                root = next((r for r, members in groups.items() if i in members), i)
                groups.setdefault(root, [root])
                if j not in groups[root]:
                    groups[root].append(j)
        for _root, members in sorted(groups.items()):
            yield Finding(
                "V203",
                severity,
                None,
                path,
                None,
                f"dimensions {', '.join(map(str, sorted(members)))} of {path} are exactly equal in "
                "every frame of every episode: one signal written twice (a duplicated channel "
                "or a copy-paste in the recorder)",
            )


@dataset_rule("V203", "values.duplicate_dimension", "warning", merge=_duplicate_partial_merge, finish=_duplicate_finish)
def duplicate_dimension(view: EpisodeView):
    """Two dimensions of an action key are exactly equal in every frame of every episode.

    A channel written twice (a wrong index in the recorder, a joint mapped onto two slots)
    looks plausible in each episode; only the dataset shows it never differs. Judged across
    the dataset, and only for dimensions that vary somewhere (a pair of constant dimensions
    is V201's).
    """
    import numpy as np

    partial = {}
    for path, _spec in view.value_keys():
        if not path.startswith("actions/"):
            continue
        arr = view.values(path)
        if arr is None or len(arr) == 0 or arr.shape[1] < 2:
            continue
        cols = np.ascontiguousarray(arr.T)
        varying = [int(d) for d in np.flatnonzero((cols != cols[:, :1]).any(axis=1))]
        groups: dict[bytes, list[int]] = {}
        for d in range(cols.shape[0]):
            groups.setdefault(cols[d].tobytes(), []).append(d)
        pairs = [(a, b) for members in groups.values() for k, a in enumerate(members) for b in members[k + 1 :]]
        partial[path] = (pairs, varying, int(arr.shape[1]))
    return partial
