"""Each stage's logic, one module per stage: ``stages/<stage>.py``.

A stage module holds its per-episode function (module-level and picklable: it runs in a
worker), its pure decisions and reductions, its result class and a ``Stage`` subclass that
names them (``stages/base.py``: ``Stage``, ``Outcome``, ``Removal``, ``Setup``). It knows
what the stage computes and nothing of how it is run: the output check, the contract's
resolution, the executor and its limits, F106/F108, the report's selection and the atomic
write are ``democli.pipeline.run_stage``'s, which calls the stage's methods.

How to add a stage: copy the stage part of ``stages/split.py`` (``episode_facts``,
``SplitResult``, ``SplitStage``) into ``stages/<name>.py``, add ``pipeline/<name>.py`` with the
public function (its option checks, then ``run_stage(NameStage(...), ...)``) and its CLI line
(``cli/<name>.py`` with ``common.stage_options``). validate, clean, dedup, filter, split,
normalize, trim, append, export, annotate (one stage per subcommand) and merge (several inputs)
are written this way; probe still calls the runner's pieces (``open_stage``, ``run_map``,
``stage_report``, ``write_version``) by hand.
"""
