"""Design specifications: what to build (frozen, keyword-only dataclasses, millimetres).

A design flows one way: :class:`Lattice` + :class:`Domain` + :class:`Grid` (specs) -> solid
function on a device (:mod:`scaffold.fields.solid`) -> triangle mesh
(:mod:`scaffold.meshing.marching_cubes`) -> file (:mod:`scaffold.io.mesh`). Constructors validate
their values and raise ``ValueError`` with what was received and what is allowed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from scaffold.design.surfaces import KIND_NAMES, SURFACE_NAMES

MAX_SIZE_MM = 1000.0
"""Largest domain edge accepted, in mm (a bone implant is far smaller)."""


def _triple(name: str, value, *, positive: bool = True) -> tuple[float, float, float]:
    if isinstance(value, (int, float)):
        value = (value, value, value)
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or three numbers, got {value!r}") from None
    if len(out) != 3:
        raise ValueError(f"{name} must be one number or three (x y z), got {len(out)} values")
    if any(not math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be finite, got {out}")
    if positive and any(v <= 0 for v in out):
        raise ValueError(f"{name} must be positive, got {out} mm")
    return out


def _choice(name: str, value: str, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(allowed)}")
    return value


@dataclass(frozen=True, kw_only=True)
class Lattice:
    """A TPMS lattice, uniform or graded.

    Attributes
    ----------
    surface : str
        One of :data:`SURFACE_NAMES`.
    kind : {'network', 'sheet'}
        Which side of the surface is solid (see :data:`KIND_NAMES`).
    porosity : float or str or SampledField
        Target void fraction in (0, 1): a number, ``linear:AXIS:P0:P1``, ``radial:PC:PE`` or a
        map (see :mod:`scaffold.design.grading`).
    cell_size : (3,) float [mm] or str or SampledField
        Unit-cell edge along x, y, z (a number means the same on all axes), or a graded size
        (``linear:AXIS:A0:A1`` or a map; isotropic then).
    terms : tuple of (A, hx, hy, hz, lambda, p)
        Terms of the general periodic surface (eq. 10 of Shi et al.), only for ``'periodic'``:
        ``phi = sum A cos(2 pi (h . r/a) / lambda + p)``, ``p`` in radians.
    blend : Blend, optional
        Smooth transition to a second surface (:class:`scaffold.design.grading.Blend`).
    fractal : Fractal, optional
        Finer TPMS carried by the surface (:class:`scaffold.design.grading.Fractal`).
    """

    surface: str = "gyroid"
    kind: str = "network"
    porosity: object = 0.7
    cell_size: object = (2.5, 2.5, 2.5)
    terms: tuple[tuple[float, float, float, float, float, float], ...] = field(default=())
    blend: object = None
    fractal: object = None

    def __post_init__(self):
        from scaffold.design.grading import SampledField, parse_grading

        _choice("surface", self.surface, SURFACE_NAMES)
        _choice("kind", self.kind, KIND_NAMES)
        if isinstance(self.porosity, (int, float)):
            p = float(self.porosity)
            if not (0.0 < p < 1.0) or not math.isfinite(p):
                raise ValueError(
                    f"porosity {self.porosity!r} must be a void fraction between 0 and 1"
                )
            object.__setattr__(self, "porosity", p)
        elif isinstance(self.porosity, str):
            parse_grading(self.porosity, (1.0, 1.0, 1.0), what="porosity")  # syntax check
        elif not isinstance(self.porosity, SampledField):
            raise TypeError(
                f"porosity must be a number, a grading string or a map, "
                f"got {type(self.porosity).__name__}"
            )
        if isinstance(self.cell_size, str):
            if self.cell_size.strip().startswith(("linear:", "radial:")):
                parse_grading(self.cell_size, (1.0, 1.0, 1.0), what="cell size")
            else:
                object.__setattr__(self, "cell_size", _triple("cell size", float(self.cell_size)))
        elif not isinstance(self.cell_size, SampledField):
            object.__setattr__(self, "cell_size", _triple("cell size", self.cell_size))
        terms = tuple(tuple(float(v) for v in t) for t in self.terms)
        if self.surface == "periodic":
            if not terms:
                raise ValueError(
                    "the 'periodic' surface needs at least one term (A hx hy hz lambda p)"
                )
            for t in terms:
                if len(t) != 6:
                    raise ValueError(
                        f"a periodic term has 6 numbers (A hx hy hz lambda p), got {t}"
                    )
                if t[4] == 0:
                    raise ValueError(
                        f"a periodic term's wavelength lambda must be non-zero, got {t}"
                    )
        elif terms:
            raise ValueError(f"terms are only used by the 'periodic' surface, not {self.surface!r}")
        object.__setattr__(self, "terms", terms)

    @property
    def is_uniform(self) -> bool:
        """Uniform porosity and cell size, one surface, no hierarchy (the fast path)."""
        return (
            isinstance(self.porosity, float)
            and isinstance(self.cell_size, tuple)
            and self.blend is None
            and self.fractal is None
        )

    @property
    def min_cell_size(self) -> float:
        """Smallest cell edge anywhere, mm."""
        if isinstance(self.cell_size, tuple):
            return min(self.cell_size)
        from scaffold.design.grading import parse_grading

        values = parse_grading(self.cell_size, (1.0, 1.0, 1.0), what="cell size").values
        return float(np.nanmin(values))


DOMAIN_SHAPES = ("box", "cylinder", "sphere", "mesh")


@dataclass(frozen=True, kw_only=True, eq=False)
class Domain:
    """The part's outer shape; the lattice is intersected with it (closed, capped faces).

    The domain has its own frame: it occupies ``[0, size]`` on each axis there, and the frame's
    corner sits at ``origin`` in the world (a mesh domain keeps the file's coordinates).

    Attributes
    ----------
    shape : {'box', 'cylinder', 'sphere', 'mesh'}
    size : (3,) float [mm]
        Bounding box of the shape: box ``(X, Y, Z)``; cylinder (axis z) ``(D, D, H)``; sphere
        ``(D, D, D)``; mesh: its bounding box.
    origin : (3,) float [mm]
        World position of the frame's corner (mesh vertices are output there).
    shell : float [mm]
        Thickness of a dense outer skin (0 = none) over the sides; the top and bottom (z) stay
        open so the pores connect to the outside.
    vertices : (V, 3) float32 [mm], faces : (F, 3) int64
        Mesh domains only: the closed triangle mesh, in the domain's frame.
    """

    shape: str = "box"
    size: tuple[float, float, float] = (10.0, 10.0, 10.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shell: float = 0.0
    vertices: np.ndarray | None = field(default=None, repr=False)
    faces: np.ndarray | None = field(default=None, repr=False)
    name: str = ""

    def __post_init__(self):
        _choice("domain shape", self.shape, DOMAIN_SHAPES)
        size = _triple("domain size", self.size)
        if max(size) > MAX_SIZE_MM:
            raise ValueError(f"domain size {size} mm exceeds {MAX_SIZE_MM:g} mm on an axis")
        if self.shape == "cylinder" and size[0] != size[1]:
            raise ValueError(f"a cylinder's size is (D, D, H); got unequal x and y {size[:2]}")
        if self.shape == "sphere" and not (size[0] == size[1] == size[2]):
            raise ValueError(f"a sphere's size is (D, D, D); got {size}")
        if (self.shape == "mesh") != (self.vertices is not None):
            raise ValueError("a mesh domain needs vertices and faces (use Domain.from_mesh)")
        shell = float(self.shell)
        if not math.isfinite(shell) or shell < 0 or shell >= min(size) / 2:
            raise ValueError(
                f"shell {self.shell!r} mm must be >= 0 and under half the smallest "
                f"edge ({min(size) / 2:g} mm)"
            )
        object.__setattr__(self, "shell", shell)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "origin", _triple("domain origin", self.origin, positive=False))

    @classmethod
    def box(cls, x: float, y: float, z: float, *, shell: float = 0.0) -> Domain:
        """Box of edges ``x, y, z`` mm."""
        return cls(shape="box", size=(x, y, z), shell=shell)

    @classmethod
    def cylinder(cls, diameter: float, height: float, *, shell: float = 0.0) -> Domain:
        """Cylinder along z of ``diameter`` and ``height`` mm."""
        return cls(shape="cylinder", size=(diameter, diameter, height), shell=shell)

    @classmethod
    def sphere(cls, diameter: float, *, shell: float = 0.0) -> Domain:
        """Sphere of ``diameter`` mm."""
        return cls(shape="sphere", size=(diameter, diameter, diameter), shell=shell)

    @classmethod
    def from_mesh(cls, vertices, faces, *, shell: float = 0.0, name: str = "mesh") -> Domain:
        """A closed triangle mesh (mm, world coordinates) as the domain.

        Raises ``ValueError`` naming the problem if the mesh is empty, open (not watertight),
        inconsistently wound or self-intersecting. An inside-out mesh (negative volume) is
        turned the right way round with a warning.
        """
        import warnings

        from scaffold.geometry.mesh import Mesh, check_mesh, self_intersections

        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1:] != (3,) or f.ndim != 2 or f.shape[1:] != (3,) or not len(f):
            raise ValueError(f"domain mesh {name!r} is empty or not a triangle mesh")
        if not np.isfinite(v).all():
            raise ValueError(f"domain mesh {name!r} has non-finite vertex coordinates")
        lo, hi = v.min(axis=0), v.max(axis=0)
        local = (v - lo).astype(np.float32)
        check = check_mesh(Mesh(local, f))
        if not check.watertight:
            raise ValueError(
                f"domain mesh {name!r} is not closed (open edges or inconsistent "
                "winding); repair it first (e.g. trimesh.repair or MeshLab)"
            )
        mesh = Mesh(local, f)
        if mesh.volume_mm3 < 0:
            warnings.warn(
                f"domain mesh {name!r} is inside out; using it with faces reversed", stacklevel=2
            )
            f = np.ascontiguousarray(f[:, ::-1])
            mesh = Mesh(local, f)
        crossing = self_intersections(mesh)
        if crossing:
            raise ValueError(
                f"domain mesh {name!r} intersects itself ({crossing} pairs of "
                "triangles cross); repair it first"
            )
        return cls(
            shape="mesh",
            size=tuple((hi - lo).tolist()),
            origin=tuple(lo.tolist()),
            shell=shell,
            vertices=local,
            faces=f,
            name=name,
        )

    @property
    def volume_mm3(self) -> float:
        """Exact volume of the shape, mm^3."""
        x, y, z = self.size
        if self.shape == "mesh":
            from scaffold.geometry.mesh import Mesh

            return Mesh(self.vertices, self.faces).volume_mm3
        return {
            "box": x * y * z,
            "cylinder": math.pi * x * x / 4.0 * z,
            "sphere": math.pi * x**3 / 6.0,
        }[self.shape]


@dataclass(frozen=True, kw_only=True)
class Grid:
    """A node grid indexed ``[z, y, x]``: node ``(i, j, k)`` at ``origin + (k, j, i) * voxel``.

    Attributes
    ----------
    origin : (3,) float [mm]
        Position of node ``[0, 0, 0]`` (x, y, z).
    voxel : float [mm]
        Node spacing (isotropic).
    shape : (3,) int
        Node counts ``(nz, ny, nx)``.
    """

    origin: tuple[float, float, float]
    voxel: float
    shape: tuple[int, int, int]

    @classmethod
    def covering(
        cls, domain: Domain, *, voxel: float | None = None, nodes: int | None = None
    ) -> Grid:
        """Grid covering ``domain`` with one node of padding outside on every side.

        Give either ``voxel`` (mm) or ``nodes`` (nodes along the longest edge).
        """
        if (voxel is None) == (nodes is None):
            raise ValueError("give exactly one of voxel (mm) or nodes (per longest edge)")
        if nodes is not None:
            if int(nodes) != nodes or nodes < 8:
                raise ValueError(
                    f"grid nodes per longest edge must be an integer >= 8, got {nodes!r}"
                )
            voxel = max(domain.size) / (int(nodes) - 1)
        voxel = float(voxel)
        if not math.isfinite(voxel) or voxel <= 0:
            raise ValueError(f"voxel size must be positive, got {voxel!r} mm")
        if voxel > min(domain.size) / 4:
            raise ValueError(
                f"voxel {voxel:g} mm is too coarse for a domain of {domain.size} mm "
                f"(at most {min(domain.size) / 4:g} mm: a quarter of the smallest edge)"
            )
        n = tuple(int(math.ceil(s / voxel - 1e-9)) + 3 for s in domain.size)  # x, y, z
        return cls(origin=(-voxel,) * 3, voxel=voxel, shape=(n[2], n[1], n[0]))

    @property
    def nodes(self) -> int:
        """Number of nodes."""
        return self.shape[0] * self.shape[1] * self.shape[2]
