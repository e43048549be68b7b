"""P1xx and T112: what ``democli probe`` finds by training a small policy on the dataset (docs/probe.md)."""

from __future__ import annotations

from democli.checks.base import framework_rule


@framework_rule("P101", "probe.no_better_than_baseline", "error")
def no_better_than_baseline():
    """The behaviour-cloning probe's best validation loss is not 10% below the mean action's.

    When the state predicts the action no better than a constant, the pairs the policy would
    learn from carry no signal: actions shuffled or misassigned across episodes, a state key
    that is not what the contract says, or actions recorded from another stream. Emitted by
    ``democli probe`` with both losses.
    """


@framework_rule("P102", "probe.diverged", "error")
def diverged():
    """Training the probe on normalised data diverges (a non-finite loss, a training loss that
    ends above where it started, or a validation loss that ends over three times its best).

    With statistics from the train split the same small network trains stably on healthy data;
    divergence points at values the statistics do not describe (a unit change, outliers, a
    constant dimension divided by a near-zero std). Emitted by ``democli probe``.
    """


@framework_rule("P103", "probe.stats_mismatch", "error")
def stats_mismatch():
    """stats.json's mean or std of a dimension differs from the train split's own (by over 5% of
    the train std), or stats.json was computed over every episode.

    Statistics taken before a split, carried from another dataset or left stale after episodes
    were removed normalise training data off centre; over every episode they leak validation
    data into training. ``key`` is the feature; the message lists the dimensions.
    """


@framework_rule("P104", "probe.group_offset", "warning")
def group_offset():
    """One session's or operator's episodes sit apart from every other episode's in a level the
    data cannot explain: the policy's residual (action minus prediction), or a state key's level
    against what the other state keys predict (the end-effector pose from the joints).

    A calibration or frame change between sessions (a camera or base moved, an offset in the
    end-effector frame, another controller's action scaling) shifts one group's data coherently;
    the policy, fitted to all, leaves that group a mean residual. ``key`` names the group
    (``metadata/session_id=...``); the message gives the action dimensions and the offsets.
    """


@framework_rule("T112", "time.action_lag", "error")
def action_lag():
    """Delta actions lead or lag the observations by k frames: an inverse-dynamics probe (the
    state and the state's next change → the action) fits the action k frames away better than
    the action at the same frame.

    The delta action recorded at frame t should be the one that moves the state from t to t+1
    (keys with ``action_type: delta``; an absolute target leads the measured state by the
    controller's tracking delay, which the probe reports but does not judge). A
    recorder that logs commands and states on separate threads, or with a buffered stream,
    offsets them by whole frames; every per-episode check passes, and a policy learns to react
    late. Positive k: actions lag (arrive k frames late); negative: they lead. Emitted by
    ``democli probe``, which scans shifts -5…+5.
    """
