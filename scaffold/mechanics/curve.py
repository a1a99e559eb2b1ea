"""Modulus against relative density for one surface and kind, and its Gibson-Ashby fit.

Each point is one periodic unit cell at a target porosity, homogenised
(:func:`scaffold.mechanics.elasticity.homogenize`); its modulus is the mean of ``E_x, E_y, E_z``
(equal for the cubic surfaces) relative to the solid's. The fit is Gibson & Ashby's scaling law
``E / E_s = C * rho^n`` (Cellular Solids, 2nd ed. 1997, eq. 5.6), least squares in log-log.

Reference: for open-cell, bending-dominated cellular solids Gibson & Ashby give ``n = 2`` and
``C ~ 1`` (fitted to foam data, their Fig. 5.9); network (skeletal) TPMS lattices such as the
gyroid network are bending-dominated, so their exponent is close to 2 (see the README's
``scaffold mechanics`` section for what this implementation reproduces).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from scaffold.mechanics.materials import Material


@dataclass(frozen=True, eq=False)
class ModulusCurve:
    """Result of :func:`modulus_curve`.

    Attributes
    ----------
    surface, kind : str
    porosity : (P,) float64
        Achieved voxel porosity of each cell.
    relative_density : (P,) float64
    relative_modulus : (P,) float64
        ``E / E_s`` (mean of the three axes).
    anisotropy : (P,) float64
        ``max(E_i) / min(E_i) - 1`` over the three axes (0 for a cubic cell).
    constant, exponent : float
        Gibson-Ashby fit ``E / E_s = constant * rho^exponent``.
    r_squared : float
        Of the log-log fit.
    material : Material
    voxels_per_cell : int
    grids : int
        Shifted voxel grids averaged per point (:func:`~scaffold.mechanics.elasticity.grid_shifts`).
    timings_s : dict
    """

    surface: str
    kind: str
    porosity: np.ndarray
    relative_density: np.ndarray
    relative_modulus: np.ndarray
    anisotropy: np.ndarray
    constant: float
    exponent: float
    r_squared: float
    material: Material
    voxels_per_cell: int
    grids: int = 1
    timings_s: dict = field(default_factory=dict)

    def relative_density_for(self, relative_modulus: float) -> float:
        """Relative density the fit gives for a target ``E / E_s``."""
        return float((relative_modulus / self.constant) ** (1.0 / self.exponent))

    def as_dict(self) -> dict:
        return {
            "surface": self.surface,
            "kind": self.kind,
            "material": self.material.as_dict(),
            "voxels_per_cell": self.voxels_per_cell,
            "grids": self.grids,
            "points": [
                {
                    "porosity": float(p),
                    "relative_density": float(r),
                    "relative_modulus": float(e),
                    "youngs_modulus_mpa": float(e * self.material.youngs_modulus_mpa),
                    "anisotropy": float(a),
                }
                for p, r, e, a in zip(
                    self.porosity,
                    self.relative_density,
                    self.relative_modulus,
                    self.anisotropy,
                    strict=True,
                )
            ],
            "gibson_ashby": {
                "constant": self.constant,
                "exponent": self.exponent,
                "r_squared": self.r_squared,
                "law": "E/E_s = constant * relative_density^exponent",
            },
            "timings_s": self.timings_s,
        }


def gibson_ashby_fit(relative_density, relative_modulus) -> tuple[float, float, float]:
    """Least-squares fit of ``E / E_s = C * rho^n`` in log-log; returns ``(C, n, R^2)``."""
    rho = np.asarray(relative_density, dtype=np.float64)
    e = np.asarray(relative_modulus, dtype=np.float64)
    if rho.shape != e.shape or rho.size < 2:
        raise ValueError("a Gibson-Ashby fit needs at least two (density, modulus) points")
    if (rho <= 0).any() or (e <= 0).any():
        raise ValueError("relative densities and moduli must be positive for a log-log fit")
    x, y = np.log(rho), np.log(e)
    n, log_c = np.polyfit(x, y, 1)
    resid = y - (n * x + log_c)
    ss = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - float((resid**2).sum()) / ss if ss > 0 else 1.0
    return float(np.exp(log_c)), float(n), r2


def default_porosities(surface: str, kind: str, points: int = 6) -> np.ndarray:
    """``points`` porosities spread over the reachable range, within 0.45-0.90."""
    from scaffold.fields.calibration import calibrate

    lo, hi = calibrate(surface, kind).reachable
    lo, hi = max(lo + 0.02, 0.45), min(hi - 0.02, 0.90)
    if not lo < hi:
        raise ValueError(f"a {surface} {kind} has no usable porosity range for a curve")
    return np.linspace(lo, hi, int(points))


def modulus_curve(
    surface: str,
    kind: str,
    *,
    porosities=None,
    voxels_per_cell: int = 16,
    grids: int = 1,
    material: Material,
    device: str = "cpu",
    solver: str | None = None,
    tol: float = 1e-8,
    progress: Callable[[str], None] | None = None,
) -> ModulusCurve:
    """Homogenised modulus of unit cells across porosity, with the Gibson-Ashby fit.

    Parameters
    ----------
    surface : str
        A surface of :data:`scaffold.design.surfaces.SURFACE_NAMES` (not ``'periodic'``).
    kind : {'network', 'sheet'}
    porosities : (P,) float, optional
        Target void fractions (default :func:`default_porosities`).
    voxels_per_cell : int
    grids : int
        Shifted voxel grids averaged per point (1: the plain grid; 8 bring the voxel scatter of
        a TPMS cell from about +-8 % to about +-1 %, at 8x the time).
    material : Material
    device, solver, tol
        As for :func:`scaffold.mechanics.elasticity.homogenize`.
    progress : callable(str), optional

    Returns
    -------
    ModulusCurve
    """
    import time

    from scaffold.design.specs import Lattice
    from scaffold.mechanics.elasticity import homogenize_lattice

    if surface == "periodic":
        raise ValueError("--curve needs a named surface; 'periodic' has user-given terms")
    Lattice(surface=surface, kind=kind)  # validates the names
    if porosities is None:
        porosities = default_porosities(surface, kind)
    porosities = np.asarray(porosities, dtype=np.float64)
    if porosities.size < 2:
        raise ValueError("a modulus curve needs at least two porosities")
    t = time.perf_counter()
    rows = []
    for p in porosities:
        if progress is not None:
            progress(f"porosity {p:.2f}")
        lattice = Lattice(surface=surface, kind=kind, porosity=float(p), cell_size=1.0)
        h = homogenize_lattice(
            lattice,
            material,
            voxels_per_cell=voxels_per_cell,
            grids=grids,
            device=device,
            solver=solver,
            tol=tol,
        )
        c = h.engineering_constants()
        e = np.array([c["E_x_mpa"], c["E_y_mpa"], c["E_z_mpa"]]) / material.youngs_modulus_mpa
        rows.append((1.0 - h.relative_density, h.relative_density, e.mean(), e))
    por, rho, rel, per_axis = (np.array(v) for v in zip(*rows, strict=True))
    constant, exponent, r2 = gibson_ashby_fit(rho, rel)
    return ModulusCurve(
        surface=surface,
        kind=kind,
        porosity=por,
        relative_density=rho,
        relative_modulus=rel,
        anisotropy=per_axis.max(axis=1) / per_axis.min(axis=1) - 1.0,
        constant=constant,
        exponent=exponent,
        r_squared=r2,
        material=material,
        voxels_per_cell=int(voxels_per_cell),
        grids=int(grids),
        timings_s={"total": time.perf_counter() - t},
    )
