"""Q2xx: dataset-level quality that filter reports (operators, coverage) and split (empty splits)."""

from __future__ import annotations

from democli.checks.base import framework_rule


@framework_rule("Q201", "quality.operator", "warning")
def operator_flagged():
    """An operator's success rate is under ``quality.min_operator_success``, or the coefficient of
    variation of their episode durations is over ``quality.max_duration_variance``.

    One struggling or inconsistent operator can supply a large share of a dataset's bad
    demonstrations; the fix is retraining or re-collecting, not silent filtering. Emitted by
    ``democli filter`` with the operator's numbers; ``key`` is ``metadata/operator_id``.

    Bad: operator ``op_3`` succeeds in 40% of episodes with ``min_operator_success: 0.8``.
    Good: every operator over the minimum, durations within ``max_duration_variance``.
    """


@framework_rule("Q202", "quality.coverage_cell", "warning")
def coverage_under_filled():
    """A cell of the contract's ``coverage.axes`` product holds fewer than ``coverage.min_per_cell``
    episodes (after filtering).

    A policy never shown the bottle on table C will not handle it; the list of under-filled
    cells is the collection quota a team needs next. Emitted by ``democli filter``; ``key`` names
    the cell (``coverage/task_variant=pick_mug,object_id=mug_2,...``).

    Bad: ``task_variant=pick_mug,object_id=mug_2`` holds 3 episodes with ``min_per_cell: 10``.
    Good: every cell of the coverage axes holds at least ``min_per_cell`` episodes.
    """


@framework_rule("Q210", "quality.split_empty", "warning")
def split_empty():
    """A split with a ratio above 0 got no episode: there are too few groups to fill every split.

    Three or four episodes (a pilot batch, a small public sample) cannot fill train 0.8, val 0.1
    and test 0.1; ``democli split`` then leaves val or test empty rather than refusing, so the chain
    goes on, and says so here with the counts. A model trained on it has nothing held out to be
    judged on: collect more groups before trusting a validation score. An empty train split is
    still refused (exit 2): normalisation statistics come from train. ``key`` is ``splits/<name>``.

    Bad: 3 sessions split with ratios ``{train: 0.8, val: 0.1, test: 0.1}``: val and test stay empty.
    Good: enough groups (``split.group_by``) that every split with a ratio above 0 gets one.
    """
