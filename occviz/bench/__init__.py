"""Viewer benchmarks: voxel archetypes, a scene to .rrd with inference, trainval-size tables."""
