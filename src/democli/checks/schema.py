"""S1xx: the keys the contract declares, with its shapes and dtypes, and nothing else."""

from __future__ import annotations

from democli.checks.base import Hit, rule
from democli.checks.view import EpisodeView


@rule("S101", "schema.missing_key", "error")
def missing_key(view: EpisodeView):
    """A key the contract declares (or the control timestamps) is absent from the episode.

    Bad: a recording made before the wrist camera was mounted, validated against a
    contract that requires ``image_wrist``.
    """
    ep = view.episode
    if "timestamps" not in ep.arrays and "timestamps" not in ep.blocked:
        yield Hit("timestamps", "the episode has no /timestamps")
    for path in sorted(view.contract.keys):
        if path not in ep.arrays and path not in ep.blocked:
            yield Hit(path, f"{path} is declared by the contract but missing")


@rule("S102", "schema.shape", "error")
def shape(view: EpisodeView):
    """A key's per-frame shape differs from the contract's ``shape``.

    Bad: ``joint_positions`` recorded as 6 values on a 7-joint arm (a joint left out).
    The timestamps must be one value per frame.
    """
    ts = view.episode.arrays.get("timestamps")
    if ts is not None and ts.frame_shape != ():
        yield Hit("timestamps", f"timestamps have shape {list(ts.shape)}; expected one value per frame")
    for path, spec in sorted(view.contract.keys.items()):
        info = view.episode.arrays.get(path)
        if info is not None and info.shape and tuple(info.frame_shape) != tuple(spec.shape):
            yield Hit(path, f"{path} has frame shape {list(info.frame_shape)}, the contract says {list(spec.shape)}")


@rule("S103", "schema.dtype", "error")
def dtype(view: EpisodeView):
    """A key's dtype differs from the contract's ``dtype``.

    Bad: float64 joint positions where the contract (and the training code's buffers)
    expect float32; uint16 depth where metres in float32 were agreed.
    """
    for path, spec in sorted(view.contract.keys.items()):
        info = view.episode.arrays.get(path)
        if info is not None and info.dtype != spec.dtype:
            yield Hit(path, f"{path} is {info.dtype}, the contract says {spec.dtype}")


@rule("S104", "schema.unexpected_key", "warning")
def unexpected_key(view: EpisodeView):
    """The episode has an observation or action key the contract does not declare.

    Usually a sensor added mid-collection without a contract change; the key is carried
    but not exported. Declare it in the contract, or ignore S104.
    """
    for group in ("observations", "actions"):
        prefix = group + "/"
        for path in sorted(view.episode.arrays):
            if path.startswith(prefix) and path not in view.contract.keys:
                yield Hit(path, f"{path} is not declared by the contract")
