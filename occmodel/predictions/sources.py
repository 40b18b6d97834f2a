"""Where predictions come from: the bundled model, a checkpoint, or a directory of prediction files.

Every consumer (evaluation, the viewer's layers, ranking, export) asks a source the same thing:
``source.predict(frame) -> occmodel.model.predictor.Prediction``. A source also says what it is
(``kind``, ``name``, ``description``), how many decoder levels it records (``decoder_depth``; 0 for
a directory) and whether it reads the camera image (``needs_image``), so scoring a directory can
skip decoding JPEGs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

from occmodel.predictions.folders import DirectorySource

__all__ = ["DirectorySource", "ModelSource", "PredictionSource", "RelabelledSource", "as_source", "folder_sources",
           "load_model"]


class PredictionSource(Protocol):
    kind: str  # "model" | "directory"
    name: str  # a short label (summaries, --pred-name)
    decoder_depth: int
    needs_image: bool

    @property
    def description(self) -> str: ...

    def predict(self, frame): ...


class ModelSource:
    """A Predictor (bundled weights or a checkpoint file) as a source."""

    kind = "model"
    needs_image = True

    def __init__(self, predictor, checkpoint: str | Path | None = None, name: str | None = None):
        self.predictor = predictor
        self.checkpoint = checkpoint
        self.name = name or (Path(checkpoint).stem if checkpoint else "bundled")
        self.decoder_depth = predictor.decoder_depth

    @property
    def description(self) -> str:
        return f"checkpoint {self.checkpoint}" if self.checkpoint else "the bundled checkpoint"

    def predict(self, frame):
        return self.predictor.predict(frame)


class RelabelledSource:
    """A model source whose Occ3D classes are mapped by name into OpenOcc v2 (Occ3D's ``others``, which
    OpenOcc v2 does not label, as free); its flow passes through where the model predicts one."""

    def __init__(self, source):
        self.source = source
        self.kind, self.name, self.needs_image = source.kind, source.name, source.needs_image
        self.decoder_depth = source.decoder_depth

    @property
    def description(self) -> str:
        return f"{self.source.description}, classes mapped to OpenOcc v2"

    def predict(self, frame):
        import dataclasses

        from occmodel.classes import OCC3D_TO_OPENOCC_V2

        p = self.source.predict(frame)
        return dataclasses.replace(p, labels=OCC3D_TO_OPENOCC_V2[p.labels])


def load_model(checkpoint: str | Path | None = None, device: str = "cpu", name: str | None = None,
               precision: str = "fp32") -> ModelSource:
    from occmodel.model.predictor import Predictor

    return ModelSource(Predictor(checkpoint, device=device, precision=precision), checkpoint, name)


def folder_sources(preds, names=()) -> list[DirectorySource]:
    """One source per prediction folder (at most two: A and B), labelled by ``names`` in order, else by the
    folder's name; two equal labels become "<label> (A)" and "<label> (B)". Bad choices raise DataError."""
    from occmodel.runtime.errors import DataError

    preds, names = list(preds or ()), list(names or ())
    if len(preds) > 2:
        raise DataError(f"--pred given {len(preds)} times: compare at most two folders (A and B)")
    if len(names) > len(preds):
        raise DataError(f"--pred-name given {len(names)} times for {len(preds)} --pred folders")
    names += [None] * (len(preds) - len(names))
    sources = [DirectorySource(p, n) for p, n in zip(preds, names)]
    if len(sources) == 2 and sources[0].name == sources[1].name:
        sources[0].name, sources[1].name = f"{sources[0].name} (A)", f"{sources[1].name} (B)"
    return sources


def as_source(obj):
    """A source as is; a bare Predictor wrapped (callers that built one themselves)."""
    if obj is None or hasattr(obj, "kind"):
        return obj
    return ModelSource(obj)
