"""The box every Viser voxel is drawn with: the right size, closed, and every face facing outwards
(a face turned inwards is culled and the voxel shows a hole). Checked with plain vector algebra."""

import numpy as np

from occviz.sinks.viser.scene import SEAM, box_mesh


def test_voxel_box_has_the_voxel_size_and_outward_faces():
    v, f = box_mesh((0.4, 0.4, 0.8))
    assert v.shape == (8, 3) and f.shape == (12, 3)
    np.testing.assert_allclose(v.max(0) - v.min(0), np.array([0.4, 0.4, 0.8]) * SEAM, rtol=1e-6)
    np.testing.assert_allclose(v.mean(0), 0.0, atol=1e-7)
    normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert (np.einsum("ij,ij->i", normals, v[f].mean(1)) > 0).all()
    # closed: every edge is shared by exactly two triangles
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()
