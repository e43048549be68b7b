"""Each stage's domain logic: per-episode functions (run in workers), decisions and reductions.

``stages/<stage>.py`` knows what the stage computes and nothing of how it is run: the
executor, the contract's resolution, the output check, the report's selection and the atomic
write are ``democli.pipeline``'s, which calls these functions. Where a stage's per-episode
function still lives in ``pipeline/<stage>.py`` (filter, split, normalize, export, report), it
is moved here as that stage's logic is next changed.
"""
