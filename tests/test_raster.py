"""UV rasterisation at texel centres."""
import numpy as np

from nbf_addon import scenes
from nbf_addon.raster import erode, rasterize


def test_full_plane_covers_every_texel_with_exact_positions():
    p = scenes.plane(half=2.0)
    s = p.rasterize(16)
    assert len(s.texel_index) == 256 and s.skipped_faces == 0
    col, row = s.texel_index % 16, s.texel_index // 16
    # uv (col+0.5)/16 maps linearly to x in [-2, 2]; row 0 is v near 0, i.e. y near -2
    assert np.allclose(s.position[:, 0], -2 + 4 * (col + 0.5) / 16)
    assert np.allclose(s.position[:, 1], -2 + 4 * (row + 0.5) / 16)
    assert np.allclose(s.normal, [0, 0, 1])


def test_a_triangle_covers_the_texel_centres_inside_it():
    uv = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])
    pos = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], float)
    nrm = np.repeat(np.array([[[0, 0, 1.0]]]), 3, axis=1)
    s = rasterize(uv, pos, nrm, 8)
    col, row = s.texel_index % 8, s.texel_index // 8
    assert np.all((col + 0.5) + (row + 0.5) <= 8)  # centres inside u + v <= 1
    assert len(s.texel_index) == 36  # 8 + 7 + ... + 1 centres strictly inside, none on the diagonal
    assert np.allclose(s.barycentric.sum(axis=1), 1)


def test_smooth_normals_interpolate_and_flat_normals_do_not():
    sphere_mesh = scenes.uv_sphere("s", (0, 0, 0), 1.0, segments=8, rings=4)
    # give every triangle its own UV cell so texels land inside faces
    t = len(sphere_mesh.triangles)
    k = int(np.ceil(np.sqrt(t)))
    cell = np.stack([np.arange(t) % k, np.arange(t) // k], 1) / k
    sphere_mesh.uv = cell[:, None, :] + np.array([[0.05, 0.05], [0.95, 0.05], [0.05, 0.95]]) / k
    for smooth in (True, False):
        sphere_mesh.smooth = smooth
        s = sphere_mesh.rasterize(128)
        p = s.position / np.linalg.norm(s.position, axis=1, keepdims=True)
        cos = np.einsum("nc,nc->n", s.normal, p)
        if smooth:  # interpolated vertex normals follow the sphere closely
            assert cos.min() > 0.9
        # flat: the face normal is constant across a triangle
        same_tri = s.triangle == s.triangle[0]
        if not smooth:
            assert np.allclose(s.normal[same_tri], s.normal[same_tri][0], atol=1e-6)
        assert np.allclose(np.einsum("nc,nc->n", s.normal, s.geometric_normal) >= 0, True)


def test_zero_area_faces_are_skipped_and_counted():
    uv = np.array([[[0, 0], [1, 0], [0, 1]], [[0.5, 0.5], [0.5, 0.5], [0.5, 0.5]], [[0, 0], [1, 0], [0, 1]]], float)
    pos = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
                    [[0, 0, 0], [0, 0, 0], [0, 0, 0]]], float)
    nrm = np.zeros((3, 3, 3))
    nrm[..., 2] = 1
    s = rasterize(uv, pos, nrm, 8)
    assert s.skipped_faces == 2  # no UV area; no 3D area
    assert set(np.unique(s.triangle)) == {0}


def test_overlapping_uvs_later_triangle_wins():
    uv = np.array([[[0, 0], [1, 0], [0, 1]]] * 2, float)
    pos = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 5], [1, 0, 5], [0, 1, 5]]], float)
    nrm = np.zeros((2, 3, 3))
    nrm[..., 2] = 1
    s = rasterize(uv, pos, nrm, 8)
    assert np.all(s.triangle == 1) and np.allclose(s.position[:, 2], 5)


def test_chunked_rasterisation_matches_one_pass():
    p = scenes.uv_sphere("s", (0, 0, 0), 1.0)
    t = len(p.triangles)
    k = int(np.ceil(np.sqrt(t)))
    cell = np.stack([np.arange(t) % k, np.arange(t) // k], 1) / k
    p.uv = cell[:, None, :] + np.array([[0, 0], [1, 0], [0, 1]]) / k
    a = rasterize(p.uv, p.triangle_positions, p.corner_normals(), 64)
    b = rasterize(p.uv, p.triangle_positions, p.corner_normals(), 64, max_candidates=50)
    assert np.array_equal(a.texel_index, b.texel_index) and np.array_equal(a.triangle, b.triangle)


def test_erode_removes_the_border():
    m = np.zeros((8, 8), bool)
    m[1:7, 1:7] = True
    assert erode(m, 1).sum() == 16 and erode(m, 2).sum() == 4
