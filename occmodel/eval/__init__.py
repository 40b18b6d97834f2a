"""Scoring one frame or a split's sums: regions, voxel metrics, RayIoU, where missed voxels were lost."""
