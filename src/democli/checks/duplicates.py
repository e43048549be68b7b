"""Q3xx: duplicate episodes, found by dedup (exact hash of the actions, DTW distance)."""

from __future__ import annotations

from democli.checks.base import framework_rule


@framework_rule("Q301", "duplicates.exact", "warning")
def exact():
    """Two episodes have the same action sequence at ``--exact-resolution`` (default 0.01).

    A file copied twice into a batch, or an export re-imported, counts one demonstration
    twice: it is over-weighted in training and, across splits, leaks. dedup keeps one copy
    (by episode id, or by quality score with ``--keep best``) and names it.

    Bad: ``episode_000007.h5`` copied as ``episode_000031.h5``: Q301 on episode_000031.
    Good: each demonstration recorded once; dedup -o keeps episode_000007 and lists the copy
    in removed.json.
    """


@framework_rule("Q302", "duplicates.near", "warning")
def near():
    """Two episodes' action sequences are within ``--near-threshold`` in DTW distance.

    An operator re-recording the same scene without a reset produces the same motion shifted
    by a few frames with sensor noise; DTW (banded) aligns the shift. Two demonstrations of the
    same task from different starts stay well above the threshold (docs/dedup.md).

    Bad: the same pick re-recorded 3 frames later with sensor noise (DTW 0.002 < 0.01).
    Good: the same task from a different start pose (DTW well above the threshold).
    """


@framework_rule("Q303", "duplicates.split_leakage", "error")
def split_leakage():
    """An episode in one split (train) duplicates one in another (val or test).

    The evaluation then measures memorisation, not generalisation. Splits come from the
    version's splits.json or the reader's split locator (RLDS ``train:3:12``).

    Bad: episode_000012 in train and its copy episode_000040 in test.
    Good: duplicates removed before ``split``, or grouped with ``--group-by`` so both land in
    one split.
    """


@framework_rule("Q304", "duplicates.against", "warning")
def against():
    """An episode duplicates one of the ``--against`` dataset (an existing dataset, a held-out set).

    A new batch that repeats demonstrations already collected adds no information; against a
    test set it is leakage. The ``--against`` dataset's episodes are never removed.

    Bad: a new batch's ``batch2__episode_000003`` equal to an episode of the ``--against`` test set.
    Good: a batch of new demonstrations only.
    """
