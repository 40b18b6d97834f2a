"""Predictions as data: folders in the two layouts in use, and the sources a pipeline asks for a frame's prediction."""
