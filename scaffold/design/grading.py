"""Spatially varying lattices: porosity and cell-size grading, hybrid blends, hierarchical pores.

Everything that varies in space is a :class:`SampledField`: values on a regular grid indexed
``[z, y, x]`` with an origin (x, y, z) and spacing (x, y, z) in mm, sampled trilinearly (inside the
Warp kernel) and clamped at its edges. Specs are parsed from the strings a user types:

* ``0.7`` — uniform;
* ``linear:AXIS:V0:V1`` — ``V0`` at the domain's low end of ``AXIS`` (x, y or z), ``V1`` at its high
  end, linear between (exact under trilinear sampling);
* ``radial:V_CENTRE:V_EDGE`` — linear in the distance from the domain's z axis, ``V_EDGE`` at the
  inscribed radius ``min(X, Y) / 2`` and beyond;
* a map (:class:`SampledField` from a file, e.g. ``scaffold analyze --porosity-map``), read as
  an image (:meth:`SampledField.from_voxels`): N voxels of size v cover N v, each value at its
  voxel's centre.

Cell-size grading keeps the surface continuous by integrating the local frequency: the lattice
coordinate along each axis is ``u_i(r) = integral_0^{r_i} ds / a(..., s, ...)`` (cumulative
trapezoid on a grid of spacing <= a_min / 8), and ``q = 2 pi u``. Where ``a`` is constant this is
``r / a`` exactly; where it changes, cells stretch smoothly and no surface tears.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

AXES = {"x": 0, "y": 1, "z": 2}
BLEND_DIRECTIONS = ("x", "y", "z", "radial")
"""Directions of a blend (the kernels' ``BLEND_WEIGHTS`` registry has the same keys)."""


@dataclass(frozen=True, kw_only=True, eq=False)
class SampledField:
    """A scalar on a regular grid over (part of) the domain, in the domain's frame.

    Attributes
    ----------
    values : (nz, ny, nx) float32
        Values at the grid's nodes; NaN = no data.
    origin : (3,) float [mm]
        Position (x, y, z) of ``values[0, 0, 0]`` relative to the domain's corner.
    spacing : (3,) float [mm]
        Node spacing (x, y, z); for an axis with one node it is unused.
    description : str
        How it was made (for reports).
    analytic : bool
        Made from a number, ``linear:`` or ``radial:`` (exact everywhere), not sampled data: a
        map is checked for coverage and clamped into range, an analytic spec is refused.
    """

    values: np.ndarray
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    description: str = ""
    analytic: bool = False

    def __post_init__(self):
        v = np.asarray(self.values, dtype=np.float32)
        if v.ndim != 3 or min(v.shape) < 1:
            raise ValueError(f"a map must be a 3-D array [z, y, x], got shape {v.shape}")
        object.__setattr__(self, "values", np.ascontiguousarray(v))
        if any(s <= 0 for s in self.spacing):
            raise ValueError(f"map spacing must be positive, got {self.spacing} mm")

    @classmethod
    def constant(cls, value: float) -> SampledField:
        """A single value everywhere."""
        return cls(
            values=np.full((1, 1, 1), value, np.float32), description=f"{value:g}", analytic=True
        )

    @classmethod
    def from_voxels(
        cls,
        values: np.ndarray,
        *,
        voxel: tuple[float, float, float],
        corner: tuple[float, float, float] = (0.0, 0.0, 0.0),
        description: str = "",
    ) -> SampledField:
        """A map read as an image: each value is its voxel's, at the voxel's centre.

        ``N`` voxels of size ``v`` with their outer corner at ``corner`` cover ``corner`` to
        ``corner + N v`` (as ImageJ, tifffile and ITK extents do); node ``[0, 0, 0]`` is at
        ``corner + v / 2``, and the half voxel beyond the outer centres holds the edge value.

        Parameters
        ----------
        values : (nz, ny, nx) float
        voxel : (3,) float [mm]
            Voxel size (x, y, z).
        corner : (3,) float [mm]
            Outer corner of voxel ``[0, 0, 0]``, from the domain's corner (x, y, z).
        """
        voxel = tuple(float(v) for v in voxel)
        return cls(
            values=values,
            origin=tuple(float(c) + 0.5 * v for c, v in zip(corner, voxel, strict=True)),
            spacing=voxel,
            description=description,
        )

    @property
    def inv_spacing(self) -> tuple[float, float, float]:
        """1 / spacing per axis (x, y, z), 0 for single-node axes."""
        n = self.values.shape[::-1]
        return tuple(1.0 / s if k > 1 else 0.0 for s, k in zip(self.spacing, n, strict=True))

    @property
    def is_constant(self) -> bool:
        """Whether the map holds a single value."""
        return self.values.size == 1

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Trilinear values at ``points`` (N, 3) [mm], clamped, as the kernels sample (NumPy)."""
        from scipy.ndimage import map_coordinates

        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        n = np.array(self.values.shape[::-1])
        u = (pts - np.asarray(self.origin)) * np.asarray(self.inv_spacing)
        u = np.clip(u, 0, n - 1)
        return map_coordinates(
            self.values.astype(np.float64), u[:, ::-1].T, order=1, mode="nearest"
        )


def _number(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{what}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"{what}: {text!r} is not finite")
    return v


GRADING_FORMS = ("NUMBER", "linear:AXIS:V0:V1", "radial:V_CENTRE:V_EDGE", "a map file")


def parse_grading(
    spec, size: tuple[float, float, float], *, what: str = "porosity"
) -> SampledField:
    """A :class:`SampledField` from a number, ``linear:...``, ``radial:...`` or a field itself.

    Parameters
    ----------
    spec : float or str or SampledField
    size : (3,) float [mm]
        The domain's bounding box (x, y, z).
    what : str
        Name used in error messages.
    """
    if isinstance(spec, SampledField):
        return spec
    if isinstance(spec, (int, float)):
        return SampledField.constant(float(spec))
    text = str(spec).strip()
    parts = text.split(":")
    if parts[0] == "linear":
        if len(parts) != 4 or parts[1] not in AXES:
            raise ValueError(f"{what} {text!r}: expected linear:AXIS:V0:V1 with AXIS x, y or z")
        a = AXES[parts[1]]
        v0, v1 = _number(parts[2], what), _number(parts[3], what)
        shape = [1, 1, 1]
        shape[2 - a] = 2
        values = np.array([v0, v1], np.float32).reshape(shape)
        spacing = [1.0, 1.0, 1.0]
        spacing[a] = size[a]
        return SampledField(values=values, spacing=tuple(spacing), description=text, analytic=True)
    if parts[0] == "radial":
        if len(parts) != 3:
            raise ValueError(f"{what} {text!r}: expected radial:V_CENTRE:V_EDGE")
        vc, ve = _number(parts[1], what), _number(parts[2], what)
        n = 129
        x = np.linspace(0, size[0], n)
        y = np.linspace(0, size[1], n)
        r = np.hypot(x[None, :] - size[0] / 2, y[:, None] - size[1] / 2) / (min(size[:2]) / 2)
        values = (vc + (ve - vc) * np.clip(r, 0, 1))[None].astype(np.float32)
        spacing = (size[0] / (n - 1), size[1] / (n - 1), 1.0)
        return SampledField(values=values, spacing=spacing, description=text, analytic=True)
    try:
        return SampledField.constant(_number(text, what))
    except ValueError:
        raise ValueError(f"{what} {text!r} is not one of: {', '.join(GRADING_FORMS)}") from None


@dataclass(frozen=True, kw_only=True)
class Blend:
    """A smooth transition to a second surface (multi-morphology scaffold).

    Attributes
    ----------
    surface : str
        The second surface (weight 1 beyond ``position``).
    direction : {'x', 'y', 'z', 'radial'}
        Along an axis, or with the distance from the domain's z axis.
    position : float [mm]
        Where both surfaces weigh one half (coordinate, or radius).
    width : float [mm]
        Transition width (10-90 % of the logistic weight).
    """

    surface: str
    direction: str = "radial"
    position: float = 3.0
    width: float = 1.0

    def __post_init__(self):
        from scaffold.design.surfaces import SURFACE_NAMES

        if self.surface not in SURFACE_NAMES or self.surface == "periodic":
            valid = ", ".join(s for s in SURFACE_NAMES if s != "periodic")
            raise ValueError(f"unknown blend surface {self.surface!r}; valid: {valid}")
        if self.direction not in BLEND_DIRECTIONS:
            raise ValueError(
                f"unknown blend direction {self.direction!r}; valid: {', '.join(BLEND_DIRECTIONS)}"
            )
        if not self.width > 0:
            raise ValueError(f"blend width must be positive, got {self.width!r} mm")

    @classmethod
    def parse(cls, text: str) -> Blend:
        """``SURFACE:DIRECTION:POSITION:WIDTH``, e.g. ``schwarz-d:radial:3:1``."""
        parts = str(text).split(":")
        if len(parts) != 4:
            raise ValueError(f"blend {text!r}: expected SURFACE:DIRECTION:POSITION_MM:WIDTH_MM")
        return cls(
            surface=parts[0],
            direction=parts[1],
            position=_number(parts[2], "blend"),
            width=_number(parts[3], "blend"),
        )


@dataclass(frozen=True, kw_only=True)
class Fractal:
    """A hierarchical pore unit: ``phi(q) + amplitude * phi(ratio * q)``.

    Attributes
    ----------
    ratio : int
        Sub-cells per cell along each axis (2-8; an integer keeps the unit cell periodic).
    amplitude : float
        Weight of the finer surface (0-1; about 0.2-0.5 carves sub-pores into the walls).
    """

    ratio: int = 3
    amplitude: float = 0.3

    def __post_init__(self):
        if int(self.ratio) != self.ratio or not 2 <= self.ratio <= 8:
            raise ValueError(f"fractal ratio must be an integer 2-8, got {self.ratio!r}")
        if not 0 < self.amplitude <= 1:
            raise ValueError(f"fractal amplitude must be in (0, 1], got {self.amplitude!r}")


def phase_map(cell_size: SampledField, size, *, pad: float):
    """Lattice coordinate ``u`` in cells on a grid covering the domain (plus ``pad`` mm).

    Returns
    -------
    origin : (3,) float [mm]
    spacing : (3,) float [mm]
    values : (nz, ny, nx, 3) float32
        ``u_x, u_y, u_z`` at each node.
    """
    a_min = float(np.nanmin(cell_size.values))
    if not a_min > 0:
        raise ValueError(f"cell size must be positive everywhere, got a minimum of {a_min:g} mm")
    step = a_min / 8.0
    lo = -pad
    counts = [max(2, int(math.ceil((s + 2 * pad) / step)) + 1) for s in size]
    spacing = tuple((s + 2 * pad) / (n - 1) for n, s in zip(counts, size, strict=True))
    axes = [lo + np.arange(n) * h for n, h in zip(counts, spacing, strict=True)]
    zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    a = cell_size.sample(np.stack([xx.ravel(), yy.ravel(), zz.ravel()], 1)).reshape(xx.shape)
    inv = 1.0 / a
    u = np.empty(a.shape + (3,), np.float64)
    for axis, arr_axis in ((0, 2), (1, 1), (2, 0)):
        n = inv.shape[arr_axis]
        mid = 0.5 * (np.take(inv, range(1, n), arr_axis) + np.take(inv, range(n - 1), arr_axis))
        first = np.take(inv, [0], arr_axis)
        cum = np.concatenate(
            [np.zeros_like(first), np.cumsum(mid * spacing[axis], arr_axis)], axis=arr_axis
        )
        # the integral starts at the padded edge; shift it so u = r / a exactly where a is uniform
        u[..., axis] = cum + lo * first
    return (lo, lo, lo), spacing, u.astype(np.float32)


def check_target(target: SampledField, domain_size, reachable, name: str) -> SampledField:
    """Validate a porosity map against the domain's extent ``domain_size`` ((x, y, z) mm)
    and the reachable range.

    NaN values are filled with the map's mean and out-of-range values clamped, each with a
    warning saying how many and where; a map that does not cover the domain, or a number /
    gradient outside the range, is refused.
    """
    import warnings

    v = target.values.astype(np.float64)
    lo, hi = reachable
    if not lo <= hi:
        raise ValueError(f"a {name} never forms one solid body with open pores")
    if not target.analytic:
        n = np.array(v.shape[::-1]) - 1
        extent_lo = np.asarray(target.origin)
        extent_hi = extent_lo + n * np.asarray(target.spacing)
        tol = 0.5 * np.asarray(target.spacing) * (1 + 1e-6)  # a node speaks for its voxel
        short = [
            (a, i)
            for i, a in enumerate("xyz")
            if n[i] > 0 and (extent_lo[i] > tol[i] or extent_hi[i] < domain_size[i] - tol[i])
        ]
        if short:
            a, i = short[0]
            half = 0.5 * target.spacing[i]  # a node is its voxel's centre
            raise ValueError(
                f"the porosity map covers {a} {extent_lo[i] - half:g}..{extent_hi[i] + half:g} mm "
                f"(its voxels) but the domain spans 0..{domain_size[i]:g} mm; give --map-origin / "
                "--map-voxel or a larger map"
            )
    bad = ~np.isfinite(v)
    where = _where(target, bad)
    if bad.all():
        raise ValueError("the porosity map has no finite values")
    if bad.any():
        warnings.warn(
            f"porosity map: {bad.sum()} NaN values ({where}) filled with the map's "
            f"mean {np.nanmean(v):.3f}",
            stacklevel=3,
        )
        v = np.where(bad, np.nanmean(v), v)
    out = (v < lo) | (v > hi)
    if out.any():
        if target.analytic:
            raise ValueError(
                f"porosity {target.description or v.ravel()[0]} goes outside what "
                f"a {name} reaches ({lo:.2f}-{hi:.2f})"
            )
        warnings.warn(
            f"porosity map: {out.sum()} values outside what a {name} reaches "
            f"({lo:.2f}-{hi:.2f}) clamped ({_where(target, out)})",
            stacklevel=3,
        )
        v = np.clip(v, lo, hi)
    return SampledField(
        values=v,
        origin=target.origin,
        spacing=target.spacing,
        description=target.description,
        analytic=target.analytic,
    )


def _where(target, mask) -> str:
    if not mask.any():
        return ""
    idx = np.argwhere(mask)
    lo = np.asarray(target.origin) + idx.min(0)[::-1] * np.asarray(target.spacing)
    hi = np.asarray(target.origin) + idx.max(0)[::-1] * np.asarray(target.spacing)
    return (
        "x y z from "
        + " ".join(f"{c:g}" for c in lo)
        + " to "
        + " ".join(f"{c:g}" for c in hi)
        + " mm"
    )
