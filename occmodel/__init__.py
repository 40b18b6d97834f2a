"""occmodel: readers of nuScenes/Occ3D, a synthetic dataset in their layout, a bundled
sparse-convolution occupancy model (after Sze & Kunze), its training, metrics and benchmarks."""

__version__ = "0.1.0"
