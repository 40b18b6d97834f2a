"""The Viser backend: a browser page to inspect one scene layer by layer (see ``app.ViserApp``)."""

from occviz.sinks.viser.app import ViserApp, layer_label, layer_names

__all__ = ["ViserApp", "layer_label", "layer_names"]
