"""Volumes sampled on hexahedral meshes: trilinear samples at points and per-element
means over natural points, weighted by the Jacobian determinant.
"""

from __future__ import annotations

import numpy as np

from scaffold.mapping.hexmesh import HexMesh, _determinants, map_points


def sample_volume(
    values: np.ndarray,
    voxel_size_mm,
    origin_mm,
    points: np.ndarray,
) -> np.ndarray:
    """Trilinear samples of a volume at points.

    Parameters
    ----------
    values : (nz, ny, nx) float
        Indexed [z, y, x]; NaN (no data) is replaced by the mean of the rest.
    voxel_size_mm, origin_mm : (3,) float [mm]
        Spacing and position of ``values[0, 0, 0]``, both in [z, y, x] order.
    points : (n, 3) float [mm]
        Positions (x, y, z); outside the volume the nearest edge value is used.

    Returns
    -------
    (n,) float64
    """
    from scipy.ndimage import map_coordinates

    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 3:
        raise ValueError(f"a volume must be 3-D [z, y, x], got shape {v.shape}")
    nan = ~np.isfinite(v)
    if nan.all():
        raise ValueError("the volume holds no data (all NaN)")
    if nan.any():
        v = np.where(nan, np.nanmean(v), v)
    pts = np.asarray(points, dtype=np.float64)
    zyx = (pts[:, ::-1] - np.asarray(origin_mm, dtype=np.float64)) / np.asarray(
        voxel_size_mm, dtype=np.float64
    )
    return map_coordinates(v, zyx.T, order=1, mode="nearest")


def element_means(mesh: HexMesh, values, voxel_size_mm, origin_mm, *, samples: int = 3):
    """(E,) float64: mean of a volume over each element (``samples^3`` natural points, det J
    weighted)."""
    g = (np.arange(samples) + 0.5) / samples * 2.0 - 1.0
    xi = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = map_points(mesh, xi).reshape(-1, 3)
    v = sample_volume(values, voxel_size_mm, origin_mm, pts).reshape(mesh.n_elements, -1)
    w = np.maximum(_determinants(mesh, xi), 0.0)
    return (v * w).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-300)
