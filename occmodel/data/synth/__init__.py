"""Synthetic nuScenes v1.0-mini + Occ3D-nuScenes dataset: procedural streets seen by a 32-beam
LiDAR and CAM_FRONT, with Occ3D labels and masks made from the same geometry.

    from occmodel.data.synth import generate
    root = generate("out/synth", scenes=10, frames=20, seed=0)

Modules: ``layout`` (streets, objects, traffic) over ``roads``/``ground``/``models``/``primitives``;
``lidar`` and ``camera`` (sensors, via ``raycast``); ``labels`` (Occ3D semantics and masks);
``plan``/``rig``/``tables`` (metadata and the JSON tables); ``frames`` (one keyframe, also the
internal API tests use for per-point classes); ``generate`` (files, workers, progress).
"""

from occmodel.data.synth.generate import generate

GENERATOR_VERSION = 1  # bump when the output of a given seed changes

__all__ = ["generate", "GENERATOR_VERSION"]
