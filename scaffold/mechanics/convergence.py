"""Is the modulus converged? The same compression at two or three voxel sizes, extrapolated.

A voxel model's apparent modulus carries a discretisation error that shrinks with the voxel
``h`` (the finite elements and the voxel staircase of the surface both). Solving at ``h``,
``r h`` and ``r^2 h`` gives the observed order ``p`` and Richardson's extrapolation to
``h -> 0``; the estimated error of the finest answer is its distance to that limit. With two
sizes the order is taken as 1 (the staircase's; an upper estimate of the error where the
elements' ``h^2`` dominates). Where the three values do not move monotonically with ``h`` they
are not in the asymptotic range: no order is claimed, and the error is the spread.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

RATIO = 1.25
"""Default ratio between successive voxel sizes of :func:`converge`."""
ASSUMED_ORDER = 1.0
"""Order used with two sizes (the voxel staircase's)."""


@dataclass(frozen=True, eq=False)
class Convergence:
    """Moduli at several voxel sizes and their extrapolation.

    Attributes
    ----------
    voxels_mm : (K,) float [mm]
        Voxel sizes, finest first.
    moduli_mpa : (K,) float [MPa]
    extrapolated_mpa : float [MPa]
        Richardson's limit (the finest modulus where no order could be observed).
    error_mpa : float [MPa]
        Estimated error of the finest modulus.
    order : float or None
        Observed order (three sizes, monotone), the assumed one (two sizes), or None.
    results : list
        The :class:`~scaffold.mechanics.elasticity.Compression` of each size, finest first.
    """

    voxels_mm: tuple
    moduli_mpa: tuple
    extrapolated_mpa: float
    error_mpa: float
    order: float | None
    results: list = field(default_factory=list, repr=False)

    @property
    def relative_error(self) -> float:
        """``error_mpa / extrapolated_mpa``."""
        return abs(self.error_mpa / self.extrapolated_mpa) if self.extrapolated_mpa else math.inf

    def as_dict(self) -> dict:
        return {
            "voxels_mm": list(self.voxels_mm),
            "moduli_mpa": list(self.moduli_mpa),
            "extrapolated_mpa": self.extrapolated_mpa,
            "error_mpa": self.error_mpa,
            "relative_error": self.relative_error,
            "order": self.order,
            "iterations": [r.iterations for r in self.results],
        }


def richardson(
    voxels: Sequence[float], values: Sequence[float]
) -> tuple[float, float, float | None]:
    """Richardson extrapolation of ``values`` measured at ``voxels`` (2 or 3, any order).

    Three sizes must be in geometric progression (ratio ``r``); the observed order is
    ``p = ln((v3 - v2) / (v2 - v1)) / ln r`` (coarsest ``v3``), clipped to ``[0.5, 4]``.

    Returns
    -------
    extrapolated, error, order
        ``error`` estimates the finest value's error; ``order`` is None where the values are
        not monotone in the voxel size (then ``extrapolated`` is the finest value and ``error``
        the spread).
    """
    h = np.asarray(voxels, dtype=float)
    v = np.asarray(values, dtype=float)
    if h.shape != v.shape or len(h) not in (2, 3) or (h <= 0).any():
        raise ValueError(
            f"Richardson extrapolation takes 2 or 3 positive voxel sizes with one value each, "
            f"got {len(h)} sizes and {len(v)} values"
        )
    order = np.argsort(h)
    h, v = h[order], v[order]
    if len(set(h.tolist())) != len(h):
        raise ValueError(f"the voxel sizes must differ, got {h.tolist()}")
    if len(h) == 2:
        r = h[1] / h[0]
        p = ASSUMED_ORDER
        limit = v[0] + (v[0] - v[1]) / (r**p - 1.0)
        return float(limit), float(abs(limit - v[0])), p
    r1, r2 = h[1] / h[0], h[2] / h[1]
    if abs(r1 - r2) > 1e-6 * r1:
        raise ValueError(f"three voxel sizes must be in geometric progression, got {h.tolist()}")
    d_fine, d_coarse = v[1] - v[0], v[2] - v[1]
    if d_fine == 0.0:
        return float(v[0]), float(abs(d_coarse)), None
    q = d_coarse / d_fine
    if q <= 1.0:  # not shrinking with h: not in the asymptotic range
        return float(v[0]), float(np.ptp(v)), None
    p = float(np.clip(math.log(q) / math.log(r1), 0.5, 4.0))
    limit = v[0] - d_fine / (r1**p - 1.0)
    return float(limit), float(abs(limit - v[0])), p


def converge(
    build: Callable[[float], object],
    voxel: float,
    material,
    *,
    sizes: int = 3,
    ratio: float = RATIO,
    **compress_options,
) -> Convergence:
    """Compress the model ``build(h)`` at ``h = voxel, ratio * voxel, ...`` and extrapolate.

    Parameters
    ----------
    build : callable(float) -> VoxelModel
        The model at a voxel size [mm].
    voxel : float [mm]
        The finest voxel.
    material : Material
    sizes : {2, 3}
    ratio : float
        Between successive sizes, > 1.
    **compress_options
        Passed to :func:`scaffold.mechanics.elasticity.compress` (axis, strain, solver, ...).

    Returns
    -------
    Convergence
    """
    from scaffold.mechanics.elasticity import compress

    if sizes not in (2, 3):
        raise ValueError(f"convergence takes 2 or 3 voxel sizes, got {sizes!r}")
    ratio = float(ratio)
    if not math.isfinite(ratio) or ratio <= 1.0:
        raise ValueError(f"the ratio between voxel sizes must be above 1, got {ratio!r}")
    voxels = [float(voxel) * ratio**k for k in range(sizes)]
    results = [compress(build(h), material, **compress_options) for h in voxels]
    moduli = [r.youngs_modulus_mpa for r in results]
    limit, error, order = richardson(voxels, moduli)
    return Convergence(
        voxels_mm=tuple(voxels),
        moduli_mpa=tuple(moduli),
        extrapolated_mpa=limit,
        error_mpa=error,
        order=order,
        results=results,
    )
