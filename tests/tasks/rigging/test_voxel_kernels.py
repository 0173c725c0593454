"""The geometric rigger's compiled voxel kernels against independent answers: scipy's distance
transform and connected components, and the inside of shapes known in closed form."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.ndimage
import scipy.sparse
import scipy.sparse.csgraph

from skelgen4d.tasks.rigging.mesh import voxelize
from skelgen4d.tasks.rigging.voxel_kernels import distance_transform, same_label_components


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_distance_transform_is_scipys(seed):
    rng = np.random.default_rng(seed)
    shape = tuple(rng.integers(5, 30, size=3))
    solid = scipy.ndimage.gaussian_filter(rng.normal(size=shape), 2.0) > 0
    solid[0] = solid[-1] = False  # background on every line through the grid is not required
    solid[:, :, 3] = True  # a solid plane: lines along it hold no background voxel
    np.testing.assert_array_equal(distance_transform(solid), scipy.ndimage.distance_transform_edt(solid))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_same_label_components_are_scipys_on_the_edges_inside_a_label(seed):
    """Against scipy on the filtered graph: the same components, numbered the same way (by their
    lowest node), on a random sparse graph with edges given once, twice or as self-loops."""
    rng = np.random.default_rng(seed)
    n, edges = 400, 700
    rows, cols = rng.integers(0, n, edges), rng.integers(0, n, edges)
    graph = scipy.sparse.csr_matrix((np.ones(edges), (rows, cols)), shape=(n, n))
    graph = (graph + scipy.sparse.csr_matrix((np.ones(50), (cols[:50], rows[:50])), shape=(n, n))).tocsr()
    label = rng.integers(0, 4, n)
    coo = graph.tocoo()
    same = label[coo.row] == label[coo.col]
    inside = scipy.sparse.coo_matrix((coo.data[same], (coo.row[same], coo.col[same])), shape=(n, n))
    want_count, want = scipy.sparse.csgraph.connected_components(inside, directed=False)
    count, got = same_label_components(graph.indptr, graph.indices, label)
    assert count == want_count and 1 < count < n
    np.testing.assert_array_equal(got, want)


def uv_sphere(radius: float, rings: int = 24, segments: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """A closed, outward-wound sphere of (2 + (rings - 1) segments) vertices."""
    theta = np.linspace(0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    vertices = radius * np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]])
    faces = []
    nxt = lambda k: (k + 1) % segments  # noqa: E731
    for k in range(segments):
        faces.append([0, 1 + k, 1 + nxt(k)])
        bottom = len(vertices) - 1
        last = 1 + (rings - 2) * segments
        faces.append([bottom, last + nxt(k), last + k])
    for r in range(rings - 2):
        a, b = 1 + r * segments, 1 + (r + 1) * segments
        for k in range(segments):
            faces += [[a + k, b + k, b + nxt(k)], [a + k, b + nxt(k), a + nxt(k)]]
    return vertices, np.array(faces)


def test_voxelize_fills_a_sphere_and_keeps_an_open_sheet():
    vertices, faces = uv_sphere(1.0)
    grid = voxelize(vertices, faces, 32)
    index = np.argwhere(np.ones(grid.solid.shape, dtype=bool))
    radius = np.linalg.norm(grid.centres(index), axis=1).reshape(grid.solid.shape)
    assert grid.solid[radius < 1 - 1.5 * grid.size].all()  # the inside, beyond the faceting
    assert not grid.solid[radius > 1 + 1.5 * grid.size].any()
    # Overlapping closed parts stay inside (winding 2); a lone triangle is kept as its surface voxels.
    second = vertices + [0.5, 0, 0]
    sheet = np.array([[3.0, 0, 0], [3.5, 0, 0], [3.0, 0.5, 0]])
    both = voxelize(
        np.concatenate([vertices, second, sheet]),
        np.concatenate([faces, faces + len(vertices), [2 * len(vertices) + np.arange(3)]]),
        48,
    )
    centres = both.centres(np.argwhere(np.ones(both.solid.shape, dtype=bool))).reshape(both.solid.shape + (3,))
    in_overlap = (np.linalg.norm(centres, axis=-1) < 0.9) & (np.linalg.norm(centres - [0.5, 0, 0], axis=-1) < 0.9)
    assert both.solid[in_overlap].all()
    on_sheet = both.contains(np.array([[3.1, 0.1, 0.0], [3.2, 0.2, 0.0]]))
    assert on_sheet.all()
    assert not both.contains(np.array([[3.1, 0.1, 0.3]])).any()
