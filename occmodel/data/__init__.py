"""Readers of the real on-disk layouts (nuScenes tables, Occ3D labels) and the synthetic generator."""
