"""One TPMS scaffold, from specs to a closed triangle mesh and a report (no file I/O here).

Stages: calibrate the level for the target porosity -> (uniform designs) solve the level on the
grid from one evaluation of the field's two terms -> evaluate the solid function on the grid
(Warp) -> correct the level so the *voxel* porosity meets the target (secant steps on the measured
porosity; per region with ``correct_regions``) -> remove loose solid pieces -> marching cubes ->
measure the mesh and the porosity per region.

Two field builders share that loop: :class:`UniformBuilder` (one level everywhere, the fast path)
and :class:`GradedBuilder` (porosity / cell-size maps, blends, hierarchical pores, skins).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from scaffold.design.grading import check_target
from scaffold.design.specs import Domain, Grid, Lattice
from scaffold.geometry.mesh import Mesh
from scaffold.runtime.device import available_memory_bytes

POROSITY_TOLERANCE = 0.002
"""Voxel porosity is corrected until within this of the target (the promise is 0.005)."""

MAX_LEVEL_CORRECTIONS = 6
LEVEL_TOLERANCE = 1e-8
"""A uniform design's level is solved until its voxel porosity (before cleanup) is this close to
the target, or within one float32 step of the level that is (:func:`solve_level`)."""
MAX_LEVEL_PASSES = 6
LABEL_ON_DEVICE = True
"""Clean a field that lives on a GPU there (union-find, :mod:`kernels.components`) rather than
copying it to the host for SciPy's labels. Both give the same pieces (tested on CPU and CUDA);
False is the baseline of ``bench/bench_cleanup.py``."""
REGION_TOLERANCE = 0.005
"""With ``correct_regions``, each region is corrected until within this of its target."""
MIN_VOXELS_PER_CELL = 4
WARN_VOXELS_PER_CELL = 8
BYTES_PER_NODE = 24
"""Peak host memory per grid node of an untiled run (field, labels, masks, mesher scratch)."""


@dataclass(frozen=True)
class Result:
    """What :func:`generate` made.

    Attributes
    ----------
    mesh : Mesh
        Closed surface in mm.
    report : dict
        Achieved values (see the README's report keys).
    """

    mesh: Mesh
    report: dict = field(repr=False)


def check_resolution(lattice: Lattice, grid: Grid) -> None:
    """Refuse fewer than 4 voxels per cell, warn under 8 (the surface is not resolved)."""
    per_cell = lattice.min_cell_size / grid.voxel
    if per_cell < MIN_VOXELS_PER_CELL:
        raise ValueError(
            f"{per_cell:.1f} voxels per cell is too few to resolve the surface (at least "
            f"{MIN_VOXELS_PER_CELL}, better {WARN_VOXELS_PER_CELL}+): use --voxel "
            f"{lattice.min_cell_size / WARN_VOXELS_PER_CELL:g} or smaller"
        )
    if per_cell < WARN_VOXELS_PER_CELL:
        warnings.warn(
            f"only {per_cell:.1f} voxels per cell: walls and porosity will be coarse "
            f"(8 or more recommended)",
            stacklevel=3,
        )


def check_cell_fits(lattice: Lattice, domain: Domain) -> None:
    """Refuse a part smaller than one unit cell along every edge: it would hold a fragment of a
    cell, not a lattice (nearly solid or nearly empty, whatever the target)."""
    cell = min(lattice.cell_size) if isinstance(lattice.cell_size, tuple) else lattice.min_cell_size
    longest = max(domain.size)
    if cell > longest:
        size = " x ".join(f"{s:g}" for s in domain.size)
        raise ValueError(
            f"cell size {cell:g} mm is larger than the part ({size} mm): it would hold less "
            f"than one cell; use --cell-size {longest:g} or smaller (or a larger part)"
        )


def check_region_size(region_size) -> tuple[float, float, float] | None:
    """``region_size`` as (x, y, z) mm, each positive and finite; None stays None."""
    if region_size is None:
        return None
    sizes = (region_size,) * 3 if np.ndim(region_size) == 0 else tuple(region_size)
    if len(sizes) != 3 or not all(np.isfinite(s) and s > 0 for s in sizes):
        raise ValueError(
            f"region size must be one positive number or three (x y z), mm; got {region_size!r}"
        )
    return tuple(float(s) for s in sizes)


def check_memory(grid: Grid, *, limit_bytes: int | None = None) -> None:
    """Refuse a grid whose estimated peak memory exceeds what is available."""
    need = grid.nodes * BYTES_PER_NODE
    have = available_memory_bytes() if limit_bytes is None else limit_bytes
    if need > have:
        nz, ny, nx = grid.shape
        raise ValueError(
            f"a grid of {nx} x {ny} x {nz} nodes needs about {need / 1e9:.1f} GB, "
            f"only {have / 1e9:.1f} GB is available: use a coarser --voxel or smaller --grid"
        )


def _versions() -> dict:
    """Versions of the packages that shaped the result (those installed)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("warp-scaffold", "warp-lang", "numpy", "scipy", "scikit-image", "trimesh", "vtk"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            continue
    return out


class UniformBuilder:
    """One level everywhere; corrected by secant steps on the level itself."""

    def __init__(self, lattice: Lattice, domain: Domain, grid: Grid):
        from scaffold.design.grading import SampledField
        from scaffold.fields.calibration import calibrate

        self.lattice, self.domain, self.grid = lattice, domain, grid
        self.cal = calibrate(lattice.surface, lattice.kind, lattice.terms)
        self.cal.check(lattice.porosity)
        self.level = float(self.cal.level_for(lattice.porosity))
        self.slope = self.cal.slope(lattice.porosity)
        self.target = SampledField.constant(lattice.porosity)
        self.target_mean = lattice.porosity
        self.previous = None
        self.level_passes = 0

    def terms(self, device, *, rows: int | None = None, z0: int = 0):
        """The field's two terms (:func:`scaffold.fields.solid.lattice_terms`), on the grid or on
        ``rows`` rows from grid row ``z0``."""
        from scaffold.fields.solid import lattice_terms

        return lattice_terms(self.lattice, self.domain, self.grid, device=device, rows=rows, z0=z0)

    def level_counts(self, terms, levels, *, row0: int = 0, rows: int | None = None):
        """``[domain, solid at each level]`` volumes from :meth:`terms` (they add up over
        bricks); bitwise :meth:`counts` of the field evaluated at each level."""
        from scaffold.fields.solid import level_counts

        return level_counts(terms, self.lattice, self.grid, levels, row0=row0, rows=rows)

    def solve_level(self, counts_at) -> None:
        """Set the level whose voxel porosity is the target (see :func:`solve_level`); the
        first pass spans +-0.005 of porosity about the calibrated level."""
        self.level, self.level_passes = solve_level(
            counts_at, self.level, self.target_mean, spread=0.005 * abs(self.slope)
        )

    def field_from_terms(self, terms, out=None):
        """The field at the level from :meth:`terms` (into ``out``, or a new array; bitwise
        :meth:`evaluate`'s)."""
        from scaffold.fields.solid import field_from_terms

        return field_from_terms(terms, self.lattice, self.grid, level=self.level, out=out)

    def evaluate(self, device, out=None, z0: int = 0):
        """The solid function on the grid, or on a brick of it starting at row ``z0``."""
        from scaffold.fields.solid import solid_field

        return solid_field(
            self.lattice, self.domain, self.grid, level=self.level, device=device, out=out, z0=z0
        )

    def counts(self, field, *, z0: int = 0, row0: int = 0, rows: int | None = None):
        """``[domain, solid]`` volumes (voxels) of ``field``, or of a brick's rows (see
        :func:`scaffold.fields.solid.voxel_porosity`); they add up over bricks."""
        from scaffold.fields.solid import voxel_porosity

        c = voxel_porosity(field, self.domain, self.grid, z0=z0, row0=row0, rows=rows)
        return np.array([c.inside, c.solid])

    def counts_and_regions(
        self, field, region_size, *, z0: int = 0, row0: int = 0, rows: int | None = None
    ):
        """(:meth:`counts`, :func:`scaffold.fields.solid.region_sums`' volumes per
        ``region_size`` region), both bitwise, from one pass over ``field``."""
        from scaffold.fields.solid import region_and_voxel_sums

        regions, c = region_and_voxel_sums(
            field, self.domain, self.grid, self.target, region_size, z0=z0, row0=row0, rows=rows
        )
        return np.array([c.inside, c.solid]), regions

    def achieved(self, sums) -> float:
        """Voxel porosity from the (summed) :meth:`counts`."""
        inside, solid = (float(v) for v in sums)
        return 1.0 - solid / inside if inside else float("nan")

    def measure(self, field) -> float:
        return self.achieved(self.counts(field))

    def step(self, achieved: float, regions=None) -> None:
        if self.previous is not None and abs(achieved - self.previous[1]) > 1e-6:
            measured = (self.level - self.previous[0]) / (achieved - self.previous[1])
            if measured * self.slope > 0:  # secant: the grid's own response
                self.slope = measured
        self.previous = (self.level, achieved)
        self.level += self.slope * (self.target_mean - achieved)

    def describe(self) -> dict:
        return {
            "level": self.level,
            "level_unit_cell": float(self.cal.level_for(self.target_mean)),
            "porosity_reachable": list(self.cal.reachable),
            "level_passes": self.level_passes,
        }


class GradedBuilder:
    """Porosity and cell-size maps, blends, hierarchical pores and skins (graded kernel).

    The level at each point comes from the calibration table at the local target porosity plus
    an *offset* map; correction adjusts the offset (globally, or per region), in porosity units.
    """

    def __init__(self, lattice: Lattice, domain: Domain, grid: Grid, *, region_size):
        from scaffold.design.grading import SampledField, parse_grading, phase_map
        from scaffold.fields.calibration import calibrate
        from scaffold.fields.solid import GradedInputs

        self.lattice, self.domain, self.grid = lattice, domain, grid
        self.region_size = region_size
        cal = calibrate(lattice.surface, lattice.kind, lattice.terms, lattice.fractal)
        cal2 = calibrate(lattice.blend.surface, lattice.kind) if lattice.blend else cal
        lo = max(cal.reachable[0], cal2.reachable[0])
        hi = min(cal.reachable[1], cal2.reachable[1])
        name = lattice.surface + (f"/{lattice.blend.surface}" if lattice.blend else "")
        target = parse_grading(lattice.porosity, domain.size, what="porosity")
        self.target = check_target(target, domain.size, (lo, hi), f"{name} {lattice.kind}")
        self.cal = cal
        self.reachable = (lo, hi)
        if isinstance(lattice.cell_size, tuple):
            # u = r / a is linear: a map of two nodes per axis spanning the grid is exact
            a = np.asarray(lattice.cell_size)
            pad = 2 * grid.voxel
            ends = [(-pad, s + pad) for s in domain.size]
            g = np.stack(np.meshgrid(ends[2], ends[1], ends[0], indexing="ij"), -1)[..., ::-1]
            phase = np.ascontiguousarray(g / a, dtype=np.float32)
            p_origin = (-pad, -pad, -pad)
            p_spacing = tuple(s + 2 * pad for s in domain.size)
        else:
            cell = parse_grading(lattice.cell_size, domain.size, what="cell size")
            if np.nanmin(cell.values) <= 0 or not np.isfinite(cell.values).all():
                raise ValueError("cell size must be positive and finite everywhere")
            p_origin, p_spacing, phase = phase_map(cell, domain.size, pad=2 * grid.voxel)
        self.inputs = GradedInputs(
            target=self.target,
            phase_origin=p_origin,
            phase_spacing=p_spacing,
            phase=phase,
            table=cal.level.astype(np.float32),
            table2=cal2.level.astype(np.float32),
            norms=(max(cal.scale, 1e-6), max(cal2.scale, 1e-6)),
        )
        self.offset = SampledField.constant(0.0)
        self.target_mean = float("nan")

    def evaluate(self, device, out=None, z0: int = 0):
        """The solid function on the grid, or on a brick of it starting at row ``z0``."""
        from scaffold.fields.solid import graded_field

        return graded_field(
            self.lattice,
            self.domain,
            self.grid,
            self.inputs,
            self.offset,
            device=device,
            out=out,
            z0=z0,
        )

    def counts(self, field, *, z0: int = 0, row0: int = 0, rows: int | None = None):
        """Per region ``[domain, solid, target x domain]`` volumes (voxels) of ``field``, or
        of a brick's rows (see :func:`scaffold.fields.solid.region_sums`); they add up over
        bricks."""
        from scaffold.fields.solid import region_sums

        return region_sums(
            field, self.domain, self.grid, self.target, self.region_size, z0=z0, row0=row0,
            rows=rows,
        )[0]  # fmt: skip

    def counts_and_regions(
        self, field, region_size, *, z0: int = 0, row0: int = 0, rows: int | None = None
    ):
        """(:meth:`counts`, the volumes per ``region_size`` region): one pass where those are
        the builder's own regions (the counts are then the region volumes)."""
        from scaffold.fields.solid import region_grid, region_sums

        counts = self.counts(field, z0=z0, row0=row0, rows=rows)
        if region_grid(self.domain, region_size) == region_grid(self.domain, self.region_size):
            return counts, counts
        regions = region_sums(
            field, self.domain, self.grid, self.target, region_size, z0=z0, row0=row0, rows=rows
        )[0]
        return counts, regions

    def achieved(self, sums) -> float:
        """Voxel porosity from the (summed) :meth:`counts`; sets ``regions`` and the
        volume-weighted ``target_mean``."""
        from scaffold.fields.solid import RegionPorosity, region_grid

        rs, n = region_grid(self.domain, self.region_size)
        reg = RegionPorosity.from_sums(np.asarray(sums), rs, n)
        self.regions = reg
        v = reg.volume
        self.target_mean = float(np.nansum(reg.target * v) / v.sum())
        return float(1.0 - np.nansum((1.0 - reg.achieved) * v) / v.sum())

    def measure(self, field) -> float:
        return self.achieved(self.counts(field))

    def step(self, achieved: float, regions=None) -> None:
        from scaffold.design.grading import SampledField

        if regions is None:
            shift = self.target_mean - achieved
            self.offset = SampledField.constant(float(self.offset.values.ravel()[0]) + shift)
            return
        nx, ny, nz = regions.counts
        err = np.nan_to_num(regions.target - regions.achieved).reshape(nz, ny, nx)
        base = (
            self.offset.values
            if self.offset.values.shape == err.shape
            else np.full(err.shape, float(self.offset.values.ravel()[0]), np.float32)
        )
        rs = regions.region_size
        self.offset = SampledField(
            values=base + err,
            origin=tuple(r / 2 for r in rs),
            spacing=rs,
            description="region offsets",
        )

    def describe(self) -> dict:
        lat = self.lattice
        return {
            "porosity_reachable": list(self.reachable),
            "grading": {
                "porosity": self.target.description or "map",
                "cell_size": (
                    list(lat.cell_size)
                    if isinstance(lat.cell_size, tuple)
                    else str(getattr(lat.cell_size, "description", lat.cell_size))
                ),
                "blend": None
                if lat.blend is None
                else {
                    "surface": lat.blend.surface,
                    "direction": lat.blend.direction,
                    "position_mm": lat.blend.position,
                    "width_mm": lat.blend.width,
                },
                "fractal": None
                if lat.fractal is None
                else {"ratio": lat.fractal.ratio, "amplitude": lat.fractal.amplitude},
                "offset_max": float(np.abs(self.offset.values).max()),
            },
        }


def make_builder(
    lattice: Lattice, domain: Domain, grid: Grid, *, region_size, correct_regions: bool = False
):
    """The field builder of a design: :class:`UniformBuilder` where one level serves
    everywhere, else :class:`GradedBuilder` (tiled and untiled runs choose alike)."""
    if lattice.is_uniform and domain.shell == 0 and not correct_regions:
        return UniformBuilder(lattice, domain, grid)
    return GradedBuilder(lattice, domain, grid, region_size=region_size)


def solve_level(counts_at, level: float, target: float, spread: float) -> tuple[float, int]:
    """The level whose voxel porosity is ``target``, for a field that depends on the level only
    by a shift (a uniform design).

    The grid's voxel porosity at level ``c`` is a smoothed quantile of the field's values inside
    the domain: a monotone, piecewise-linear function of ``c`` whose value at any level follows
    from one evaluation of the field's two terms (:func:`scaffold.fields.solid.lattice_terms`). Each
    pass counts three levels ``c - spread, c, c + spread`` at once; the root of the parabola
    through them is the next level. A pass ends the search when the middle level is on target to
    :data:`LEVEL_TOLERANCE`, or when the parabola's root and the chord's agree to it (the
    counts are near-linear there), which is one pass from a calibrated level.

    Parameters
    ----------
    counts_at : callable((3,) levels) -> (4,) float64
        ``[domain, solid at each level]`` volumes of the grid (voxels).
    level : float
        Start (the unit cell's calibrated level).
    target : float
        Porosity.
    spread : float
        Level step of the first pass (units of ``phi``; a few thousandths of porosity).

    Returns
    -------
    level : float
    passes : int
        Count passes made.
    """
    f32 = lambda v: float(np.float32(v))  # noqa: E731 - the kernels take levels in float32
    c, d = f32(level), abs(spread)
    for n in range(1, MAX_LEVEL_PASSES + 1):
        x = np.array([f32(c - d), c, f32(c + d)])
        inside, *solid = (float(v) for v in counts_at(x))
        y = np.asarray(solid) / inside - (1.0 - target)  # solid fraction minus the wanted one
        if abs(y[1]) <= LEVEL_TOLERANCE or not y[2] > y[0]:
            return c, n  # on target, or flat here: the secant correction takes over
        slope = (y[2] - y[0]) / (x[2] - x[0])
        chord = x[1] - y[1] / slope
        root = _parabola_root(x, y, near=chord)
        bracketed = y[0] <= 0.0 <= y[2]
        if bracketed and abs(root - chord) * slope <= LEVEL_TOLERANCE:
            return f32(root), n
        # the next pass centred on the estimate, spanning its uncertainty
        ulp = float(np.spacing(np.float32(root)))
        d = max(4 * abs(root - chord), 4 * ulp) if bracketed else max(2 * abs(root - c), d)
        c = f32(root)
    return c, MAX_LEVEL_PASSES


def _parabola_root(x: np.ndarray, y: np.ndarray, *, near: float) -> float:
    """The root nearest ``near`` of the parabola through three points (the chord's if none)."""
    a, b, c = np.polyfit(x - x[1], y, 2)
    if abs(a) < 1e-300:
        return near
    disc = b * b - 4 * a * c
    if disc < 0:
        return near
    roots = x[1] + (-b + np.array([-1.0, 1.0]) * np.sqrt(disc)) / (2 * a)
    return float(roots[np.argmin(np.abs(roots - near))])


def default_region_size(lattice: Lattice, domain: Domain) -> tuple[float, float, float]:
    """Regions of two cells (at least a quarter of the smallest domain edge), mm."""
    cell = (
        lattice.min_cell_size
        if not isinstance(lattice.cell_size, tuple)
        else max(lattice.cell_size)
    )
    edge = max(2.0 * cell, min(domain.size) / 4.0)
    return (edge, edge, edge)


def generate(
    lattice: Lattice,
    domain: Domain,
    grid: Grid,
    *,
    device: str = "cpu",
    keep_islands: bool = False,
    mesher: str | None = None,
    region_size=None,
    correct_regions: bool = False,
    progress: Callable[[str], None] | None = None,
) -> Result:
    """Generate a closed TPMS scaffold.

    Parameters
    ----------
    lattice : Lattice
        Surface, kind, target porosity (uniform or graded) and cell size.
    domain : Domain
        Outer shape the lattice is cut to.
    grid : Grid
        Voxel grid (see :meth:`Grid.covering`).
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
    keep_islands : bool
        Keep solid pieces not connected to the main body (default: remove them).
    mesher : {'skimage', 'vtk', 'fused', 'warp'}, optional
        Marching-cubes backend; default by device.
    region_size : float or (3,) float [mm], optional
        Regions of the ``porosity_regions`` report (default :func:`default_region_size`).
    correct_regions : bool
        Re-calibrate per region until each region's porosity is within tolerance (graded).
    progress : callable(str), optional
        Called with each stage's name as it starts.

    Returns
    -------
    Result
    """
    from scaffold.geometry.mesh import check_mesh
    from scaffold.meshing.marching_cubes import default_mesher, marching_cubes
    from scaffold.runtime.device import resolve_device, warp

    def stage(name):
        if progress is not None:
            progress(name)
        return time.perf_counter()

    dev = resolve_device(device)
    check_cell_fits(lattice, domain)
    check_resolution(lattice, grid)
    check_memory(grid)
    region_size = check_region_size(region_size) or default_region_size(lattice, domain)
    timings = {}

    t = stage("calibrate")
    builder = make_builder(
        lattice, domain, grid, region_size=region_size, correct_regions=correct_regions
    )
    timings["calibrate"] = time.perf_counter() - t

    t = stage("field")
    wp = warp()
    settled = settle(
        builder, dev, region_size, keep_islands=keep_islands, correct_regions=correct_regions
    )
    field_arr, host, islands, achieved, iterations, regions = settled
    wp.synchronize_device(dev)
    timings["islands"] = builder.islands_time
    timings["field"] = time.perf_counter() - t - timings["islands"]
    if achieved >= 1.0:
        raise ValueError("the design has no solid inside the domain; make the domain larger")
    check_porosity_met(builder, achieved, iterations)

    t = stage("mesh")
    if host is None and (mesher or default_mesher(dev)) != "fused":
        host = field_arr.numpy()  # the other meshers read the field (or its winding) on the host
    source = host if dev == "cpu" and host is not None else field_arr
    mesh = marching_cubes(source, grid, backend=mesher, host=host)
    if any(domain.origin):
        mesh = mesh.translated(domain.origin)
    timings["mesh"] = time.perf_counter() - t

    t = stage("measure")
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:  # area and volume beside the topology check
        measured = pool.submit(lambda: mesh.volume_mm3)
        topo = check_mesh(mesh)
        volume = measured.result()
    timings["measure"] = time.perf_counter() - t

    report = {
        **design_report(lattice, domain, grid),
        "porosity_target": builder.target_mean,
        "porosity_voxel": achieved,
        "porosity_mesh": 1.0 - volume / domain.volume_mm3,
        **builder.describe(),
        "level_corrections": iterations,
        **region_report(regions),
        "watertight": topo.watertight,
        "triangles": int(len(mesh.faces)),
        "vertices": int(len(mesh.vertices)),
        "surface_area_mm2": mesh.area_mm2,
        "solid_volume_mm3": volume,
        "domain_volume_mm3": domain.volume_mm3,
        "euler_number": topo.euler_number,
        "genus": (2 * topo.bodies - topo.euler_number) // 2,
        "bodies": topo.bodies,
        "islands": {
            "count": islands.count,
            "volume_mm3": islands.volume_mm3,
            "removed": islands.removed,
            "cavities": islands.cavities,
            "cavity_volume_mm3": islands.cavity_volume_mm3,
        },
        "device": dev,
        "mesher": mesher or default_mesher(dev),
        "timings_s": timings,
        "versions": _versions(),
    }
    return Result(mesh=Mesh(mesh.vertices, mesh.faces), report=report)  # GPU copy let go


def design_report(lattice: Lattice, domain: Domain, grid: Grid) -> dict:
    """The report's description of the design: surface, kind, cell size, domain and grid."""
    return {
        "surface": lattice.surface,
        "kind": lattice.kind,
        "cell_size_mm": (
            list(lattice.cell_size)
            if isinstance(lattice.cell_size, tuple)
            else str(getattr(lattice.cell_size, "description", lattice.cell_size))
        ),
        "domain": {
            "shape": domain.shape,
            "size_mm": list(domain.size),
            "origin_mm": list(domain.origin),
            "shell_mm": domain.shell,
            **({"file": domain.name} if domain.shape == "mesh" else {}),
        },
        "voxel_mm": grid.voxel,
        "grid_nodes_zyx": list(grid.shape),
    }


def region_report(regions) -> dict:
    """The report's per-region porosity: each non-empty region's bounds, target, achieved and
    share of the domain, the region size and the largest error."""
    rows = [
        {
            "index": r,
            "bounds_mm": [list(b) for b in regions.bounds(r)],
            "target": float(regions.target[r]),
            "achieved": float(regions.achieved[r]),
            "volume_fraction": float(regions.volume[r] / regions.volume.sum()),
        }
        for r in range(len(regions.volume))
        if regions.volume[r] > 0
    ]
    errors = [abs(row["achieved"] - row["target"]) for row in rows]
    return {
        "porosity_regions": rows,
        "porosity_region_size_mm": list(regions.region_size),
        "porosity_region_max_error": max(errors) if errors else float("nan"),
    }


def _labels_on_device(device) -> bool:
    """Whether a field on ``device`` is cleaned where it is (:data:`LABEL_ON_DEVICE`)."""
    return LABEL_ON_DEVICE and str(device).startswith("cuda")


def settle(
    builder,
    device: str,
    region_size,
    *,
    keep_islands: bool = False,
    correct_regions: bool = False,
):
    """Evaluate, clean and correct until the voxel porosity meets the target.

    Each round evaluates the field, removes loose pieces and fills closed pores (so the
    correction sees the final solid) and measures the porosity with the porosity per
    ``region_size`` (mm) region in the same pass, until within tolerance or
    ``MAX_LEVEL_CORRECTIONS``. Where a uniform design's calibrated level misses, the level is
    solved on the grid from one evaluation of the field's two terms (:func:`solve_level`: the
    raw field's voxel porosity on target to 1e-8) and the field formed from them at it.
    Otherwise (graded designs, or where the cleanup still moves the porosity past the
    tolerance) secant steps correct the level (per region with ``correct_regions``).

    Returns
    -------
    field : wp.array3d
    host : ndarray or None
        The field copied to the host, or None where it was cleaned on a GPU
        (:data:`LABEL_ON_DEVICE`) and never copied.
    islands : Islands
    achieved : float
    iterations : int
    regions : RegionPorosity
        The final field's porosity per ``region_size`` region (the report's).
    """
    from scaffold.fields.islands import remove_islands
    from scaffold.fields.solid import RegionPorosity, region_grid
    from scaffold.runtime.device import warp

    wp = warp()
    field_arr = None
    iterations = 0
    builder.islands_time = 0.0
    formed = False
    while True:
        if not formed:
            field_arr = builder.evaluate(device, out=field_arr)
        formed = False
        t_islands = time.perf_counter()
        if _labels_on_device(field_arr.device):
            # union-find where the field is (equal to SciPy's labels, tested on CUDA too)
            islands = remove_islands(field_arr, builder.grid, keep=keep_islands)
            wp.synchronize_device(field_arr.device)
            host = None
        else:
            host = field_arr.numpy()  # on the CPU a view: cleaned in place
            islands = remove_islands(host, builder.grid, keep=keep_islands)
            moved = not str(field_arr.device).startswith("cpu")
            if moved and (islands.count or islands.cavities) and islands.removed:
                field_arr = wp.array(host, dtype=float, device=device)
        builder.islands_time += time.perf_counter() - t_islands
        sums, region_sums = builder.counts_and_regions(field_arr, region_size)
        achieved = builder.achieved(sums)
        converged = abs(achieved - builder.target_mean) <= POROSITY_TOLERANCE and not (
            correct_regions and _region_error(builder) > REGION_TOLERANCE
        )
        if converged or iterations == MAX_LEVEL_CORRECTIONS:
            regions = RegionPorosity.from_sums(
                np.asarray(region_sums), *region_grid(builder.domain, region_size)
            )
            return field_arr, host, islands, achieved, iterations, regions
        if hasattr(builder, "solve_level") and not builder.level_passes:
            # uniform and off target: the level from one evaluation of the field's terms, and
            # the field formed at it
            terms = builder.terms(device)
            builder.solve_level(lambda levels, t=terms: builder.level_counts(t, levels))
            field_arr = builder.field_from_terms(terms, out=field_arr)
            del terms
            formed = True
        else:
            builder.step(achieved, builder.regions if correct_regions else None)
        iterations += 1


def check_porosity_met(builder, achieved: float, iterations: int) -> None:
    """Refuse a result whose voxel porosity missed the target by more than
    :data:`POROSITY_TOLERANCE` after the corrections (the promise is kept or nothing is made)."""
    target = builder.target_mean
    if abs(achieved - target) <= POROSITY_TOLERANCE:
        return
    lat = builder.lattice
    lo, hi = builder.describe()["porosity_reachable"]
    raise ValueError(
        f"a {lat.surface} {lat.kind} reached voxel porosity {achieved:.3f} for a target of "
        f"{target:.3f} (+-{POROSITY_TOLERANCE:g}) after {iterations} level corrections; near "
        f"the ends of its range ({lo:.2f}-{hi:.2f}) or with few cells in the part the solid "
        "falls apart on the grid: choose a porosity further inside the range, a smaller "
        "--cell-size or a finer --voxel"
    )


def _region_error(builder) -> float:
    regions = getattr(builder, "regions", None)
    if regions is None:
        return 0.0
    err = np.abs(regions.target - regions.achieved)
    return float(np.nanmax(err)) if np.isfinite(err).any() else 0.0
