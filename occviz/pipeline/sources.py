"""The viewer's prediction sources from command-line or session choices: no model, the bundled model,
a checkpoint, or one or two prediction folders (a comparison). Bad choices are bad input (DataError)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence

from occmodel.runtime.errors import DataError


def set_cpu_threads(device: str) -> None:
    """On the CPU the viewer runs torch on one thread (``OCCVIZ_TORCH_THREADS`` overrides): measured
    here, one frame took 0.12-0.2 s on one thread but 10-30 s on two while another process held
    a core (the sparse layers' many small ops spin-wait on each other), and the viewer always
    shares the machine with its own logging and rendering."""
    if device == "cpu":
        threads = os.environ.get("OCCVIZ_TORCH_THREADS", "1")
        if not threads.isdigit() or int(threads) < 1:
            raise DataError(f"OCCVIZ_TORCH_THREADS={threads!r}: expected a whole number >= 1")
        from occmodel.runtime.threads import default_threads

        default_threads(int(threads))  # a default: an explicit --threads N stays in force


def load_predictor(checkpoint: Optional[Path], device: str, precision: str = "fp32"):
    """The model the viewer runs on the fly (a checkpoint file or the bundled default) as a source.
    A bad checkpoint or a device this machine lacks is bad input (one line from the CLI), not a crash."""
    from occmodel.model.checkpoint import CheckpointError
    from occmodel.predictions.sources import load_model

    set_cpu_threads(device)
    try:
        return load_model(checkpoint, device, precision=precision)
    except CheckpointError as e:
        raise DataError(str(e)) from None


def open_sources(no_model: bool = False, checkpoint: Optional[Path] = None, device: str = "cpu",
                 preds: Sequence[Path] = (), pred_names: Sequence[str] = (), precision: str = "fp32") -> list:
    """[] (no model), [the model], or one source per prediction folder (at most two: A and B)."""
    preds, pred_names = list(preds or ()), list(pred_names or ())
    if precision != "fp32" and (no_model or preds):
        raise DataError(f"--precision {precision} sets the model the viewer runs; with "
                        f"{'--no-model' if no_model else '--pred'} none runs")
    if not preds:
        if pred_names:
            raise DataError("--pred-name labels a --pred folder; give --pred DIR")
        return [] if no_model else [load_predictor(checkpoint, device, precision)]
    if no_model:
        raise DataError("--no-model and --pred: choose one (data only, or predictions from a folder)")
    if checkpoint is not None:
        raise DataError("--checkpoint and --pred: choose one (a model to run, or folders of predictions)")
    from occmodel.predictions.sources import folder_sources

    return folder_sources(preds, pred_names)
