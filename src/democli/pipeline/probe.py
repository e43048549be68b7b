"""probe: train a small behaviour-cloning policy on the train split and judge the dataset by it.

The stage is ``stages.probe.ProbeStage``: its map reads each train and val episode's state and
action vectors (the contract's ``export:`` block) in a worker; its reduce folds them in
episode-id order into the training set, trains, and turns what it sees into P findings and
T112 (docs/probe.md). This module checks the options and runs it.
"""

from __future__ import annotations

from pathlib import Path

from democli.errors import UsageError
from democli.pipeline import RunOptions, run_stage
from democli.stages import probe as stage
from democli.stages.probe import MAX_FRAMES as MAX_FRAMES
from democli.stages.probe import ProbeContext as ProbeContext
from democli.stages.probe import ProbeResult as ProbeResult
from democli.stages.probe import ProbeStage
from democli.stages.probe import episode_vectors as episode_vectors


def probe(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    epochs: int = 50,
    seed: int = 0,
    backend: str = "auto",
    max_frames: int = MAX_FRAMES,
    lag_tolerance: int = 0,
    new_contract: bool = False,
    input_format: str = "auto",
    run: RunOptions | None = None,
) -> ProbeResult:
    """Train the probe on input_path's train split, evaluate on val (docs/probe.md); with ``out``,
    write a version carrying reports/probe.json."""
    if epochs < 1:
        raise UsageError(f"--epochs must be at least 1, got {epochs}")
    if backend not in ("auto", "numpy", "torch"):
        raise UsageError(f"--backend must be auto, numpy or torch; got {backend!r}")
    if backend == "torch" and not stage.torch_available():
        raise UsageError("--backend torch: torch is not installed", hint="pip install torch, or use --backend numpy")
    if backend == "auto":
        backend = "torch" if stage.torch_available() else "numpy"
    probe_stage = ProbeStage(
        epochs=epochs, seed=seed, backend=backend, max_frames=max_frames, lag_tolerance=lag_tolerance
    )
    return run_stage(
        probe_stage, input_path, out, contract=contract, new_contract=new_contract, input_format=input_format, run=run
    )
