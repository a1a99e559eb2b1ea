"""Isoparametric hexahedron kernels against a NumPy reference, on each device."""

import numpy as np
import pytest

from scaffold.runtime.device import warp

# Corner signs in the documented VTK order (written out, not computed like the kernel does).
SIGNS = np.array(
    [
        [-1, -1, -1],
        [1, -1, -1],
        [1, 1, -1],
        [-1, 1, -1],
        [-1, -1, 1],
        [1, -1, 1],
        [1, 1, 1],
        [-1, 1, 1],
    ],
    dtype=np.float64,
)


def np_shape(xi):
    """(n, 8) shape functions of eq. 13 at (n, 3) natural points."""
    return np.prod(1.0 + SIGNS[None, :, :] * xi[:, None, :], axis=2) / 8.0


def np_jacobian(corners, xi):
    """(n, 3, 3) J[r, c] = dx_r/dxi_c by central differences of the NumPy forward map."""
    h = 1e-6
    jac = np.empty((len(xi), 3, 3))
    for c in range(3):
        d = np.zeros(3)
        d[c] = h
        jac[:, :, c] = (np_shape(xi + d) @ corners - np_shape(xi - d) @ corners) / (2 * h)
    return jac


def random_elements(n, rng, distortion=0.2):
    """``n`` distorted unit-ish hexahedra (corners of a 2 mm cube moved by up to distortion*2)."""
    base = SIGNS + 1.0  # cube [0, 2]^3
    corners = base[None] + rng.uniform(-1, 1, (n, 8, 3)) * 2.0 * distortion
    corners += rng.uniform(-5, 5, (n, 1, 3))  # anywhere in space
    return corners


def _mesh_arrays(corners, device):
    wp = warp()
    verts = wp.array(corners.reshape(-1, 3).astype(np.float32), dtype=wp.vec3, device=device)
    cells = np.arange(corners.shape[0] * 8, dtype=np.int32).reshape(-1, 8)
    cells = wp.array(cells, dtype=wp.int32, device=device)
    return verts, cells


def test_shape_functions_partition_of_unity_and_kronecker():
    xi = np.random.default_rng(0).uniform(-1, 1, (100, 3))
    np.testing.assert_allclose(np_shape(xi).sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np_shape(SIGNS), np.eye(8), atol=1e-12)


def test_forward_map_and_jacobian_match_numpy(device):
    from kernels.hexmap import forward_map

    wp = warp()
    rng = np.random.default_rng(1)
    corners = random_elements(64, rng)
    xi = rng.uniform(-1, 1, (64, 3))
    verts, cells = _mesh_arrays(corners, device)
    points = wp.empty(64, dtype=wp.vec3, device=device)
    jac = wp.empty(64, dtype=wp.mat33, device=device)
    wp.launch(
        forward_map,
        dim=64,
        inputs=[
            verts,
            cells,
            wp.array(np.arange(64, dtype=np.int32), dtype=wp.int32, device=device),
            wp.array(xi.astype(np.float32), dtype=wp.vec3, device=device),
        ],
        outputs=[points, jac],
        device=device,
    )
    want = np.einsum("ni,nij->nj", np_shape(xi), corners)
    np.testing.assert_allclose(points.numpy(), want, atol=2e-5)
    want_j = np.stack([np_jacobian(corners[n], xi[n : n + 1])[0] for n in range(64)])
    np.testing.assert_allclose(jac.numpy(), want_j, atol=2e-4)


def _inverse(corners, element, points, device, tol=1e-5):
    from kernels.hexmap import inverse_map

    wp = warp()
    verts, cells = _mesh_arrays(corners, device)
    n = len(points)
    xi = wp.empty(n, dtype=wp.vec3, device=device)
    ok = wp.empty(n, dtype=wp.int32, device=device)
    wp.launch(
        inverse_map,
        dim=n,
        inputs=[
            verts,
            cells,
            wp.array(element.astype(np.int32), dtype=wp.int32, device=device),
            wp.array(points.astype(np.float32), dtype=wp.vec3, device=device),
            tol,
        ],
        outputs=[xi, ok],
        device=device,
    )
    return xi.numpy().astype(np.float64), ok.numpy()


def test_inverse_map_recovers_natural_coordinates(device):
    rng = np.random.default_rng(2)
    corners = random_elements(200, rng, distortion=0.22)
    xi = rng.uniform(-1, 1, (200, 3))
    points = np.einsum("ni,nij->nj", np_shape(xi), corners)
    got, ok = _inverse(corners, np.arange(200), points, device)
    assert ok.all()
    np.testing.assert_allclose(got, xi, atol=1e-3)
    # and the recovered point maps back onto the query (the convergence promise, in mm)
    back = np.einsum("ni,nij->nj", np_shape(got), corners)
    np.testing.assert_allclose(back, points, atol=2e-5)


def test_inverse_map_of_outside_point_is_outside(device):
    rng = np.random.default_rng(3)
    corners = random_elements(50, rng, distortion=0.1)
    xi = rng.uniform(1.1, 1.4, (50, 3)) * rng.choice([-1, 1], (50, 3))
    points = np.einsum("ni,nij->nj", np_shape(xi), corners)
    got, ok = _inverse(corners, np.arange(50), points, device)
    assert ok.all()
    assert (np.abs(got).max(axis=1) > 1.0).all()
    np.testing.assert_allclose(got, xi, atol=1e-3)


def test_identity_on_reference_cube(device):
    """The cube [-1, 1]^3 maps onto itself: x = xi, J = I, det J = 1 everywhere."""
    from kernels.hexmap import element_quality

    wp = warp()
    corners = SIGNS[None].copy()
    rng = np.random.default_rng(4)
    pts = rng.uniform(-1, 1, (30, 3))
    got, ok = _inverse(corners, np.zeros(30), pts, device)
    assert ok.all()
    np.testing.assert_allclose(got, pts, atol=1e-6)
    verts, cells = _mesh_arrays(corners, device)
    q = wp.empty((1, 3), dtype=float, device=device)
    wp.launch(element_quality, dim=1, inputs=[verts, cells], outputs=[q], device=device)
    np.testing.assert_allclose(q.numpy()[0], [1.0, 1.0, 1.0], atol=1e-6)


def test_element_quality_matches_numpy_determinants(device):
    from kernels.hexmap import element_quality

    wp = warp()
    rng = np.random.default_rng(5)
    corners = random_elements(40, rng, distortion=0.25)
    verts, cells = _mesh_arrays(corners, device)
    q = wp.empty((40, 3), dtype=float, device=device)
    wp.launch(element_quality, dim=40, inputs=[verts, cells], outputs=[q], device=device)
    g = 1 / np.sqrt(3)
    pts = np.concatenate([SIGNS, SIGNS * g, np.zeros((1, 3))])
    dets = np.stack([np.linalg.det(np_jacobian(c, pts)) for c in corners])
    np.testing.assert_allclose(q.numpy()[:, 0], dets.min(axis=1), rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(q.numpy()[:, 1], dets.max(axis=1), rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("flip", ["mirror", "collapse"])
def test_inverted_and_degenerate_elements_have_nonpositive_determinant(flip, device):
    from kernels.hexmap import element_quality

    wp = warp()
    corners = (SIGNS + 1.0)[None].copy()
    if flip == "mirror":
        corners[0, :, 0] *= -1.0  # mirrored: left-handed
    else:
        corners[0, 6] = corners[0, 0]  # corner 6 pulled onto corner 0: tangled
    verts, cells = _mesh_arrays(corners, device)
    q = wp.empty((1, 3), dtype=float, device=device)
    wp.launch(element_quality, dim=1, inputs=[verts, cells], outputs=[q], device=device)
    assert q.numpy()[0, 0] <= 0.0
