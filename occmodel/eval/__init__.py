"""Scoring: voxel metrics, RayIoU, regions, attribution."""
