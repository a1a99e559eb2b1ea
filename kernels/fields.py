"""Kernels that evaluate TPMS solid functions on voxel grids, and count voxel porosity.

Grids are node grids indexed ``[z, y, x]``: node ``(i, j, k)`` sits at
``origin + (k * h_x, j * h_y, i * h_z)`` mm. Kernel factories are memoised: a kernel is built once
per (surface, kind, domain) and compiled in its own module.
"""

import functools
import math

import warp as wp

from kernels.domains import DOMAINS
from kernels.surfaces import KINDS, SEPARABLE, SURFACES, axis_terms

TWO_PI = 2.0 * math.pi


@wp.func
def node_position(i: int, j: int, k: int, origin: wp.vec3, spacing: wp.vec3) -> wp.vec3:
    """Position in mm of node ``[i, j, k]`` (z, y, x indices)."""
    return wp.vec3(
        origin[0] + float(k) * spacing[0],
        origin[1] + float(j) * spacing[1],
        origin[2] + float(i) * spacing[2],
    )


@wp.func
def close_against(f: float, d: float, sdf_scale: float, h: float) -> float:
    """Intersect a lattice's solid function with the domain (signed distance ``d`` mm).

    ``max(f, d * sdf_scale)``, then kept clearly off the level set (by 1/1000 of a voxel's change
    in ``f``) so no two mesh vertices coincide, as they would where a node lies on a domain face.
    """
    g = wp.max(f, d * sdf_scale)
    eps = 1.0e-3 * sdf_scale * h
    if wp.abs(g) < eps:
        g = eps
    return g


@wp.func
def _row_end(k: int, nx: int) -> int:
    return nx


@wp.func
def _node_end(k: int, nx: int) -> int:
    return k + 1


def sweep_end(rows: bool):
    """Where a grid kernel's thread at column ``k`` of a row of ``nx`` stops its sweep along x:
    with ``rows``, the row's end (one thread per (z, y) row, launched over ``(nz, ny, 1)``:
    the CPU's form, the compiler keeps a row's y and z terms out of the sweep), else ``k + 1``
    (one thread per node, launched over ``(nz, ny, nx)``). For ``wp.static`` in a kernel."""
    return _row_end if rows else _node_end


@wp.kernel
def axis_table_kernel(
    origin: wp.vec3, spacing: wp.vec3, inv_cell: wp.vec3, table: wp.array(dtype=wp.vec4)
):
    """``table[k]``: :func:`kernels.surfaces.axis_terms` of grid column ``k``'s ``X = 2 pi x /
    a``, computed as the grid kernels compute it (so bitwise their values)."""
    k = wp.tid()
    q = wp.cw_mul(node_position(0, 0, k, origin, spacing), inv_cell) * TWO_PI
    table[k] = axis_terms(q[0])


@wp.func
def row_axis_terms(i: int, j: int, origin: wp.vec3, spacing: wp.vec3, inv_cell: wp.vec3):
    """:func:`kernels.surfaces.axis_terms` of grid row ``(i, j)``'s ``Y`` and ``Z``."""
    q = wp.cw_mul(node_position(i, j, 0, origin, spacing), inv_cell) * TWO_PI
    return axis_terms(q[1]), axis_terms(q[2])


def sweeps_table(surface: str, rows: bool) -> bool:
    """Whether a grid kernel of ``surface`` reads the x terms from :func:`axis_table_kernel`'s
    table: on the CPU's rows (``rows``) for a separable surface."""
    return rows and surface in SEPARABLE


@functools.cache
def solid_field_kernel(surface: str, kind: str, domain: str, rows: bool = False):
    """Kernel writing the solid function ``max(kind(phi(q), level), sdf * sdf_scale)``.

    Parameters (in order): ``origin: vec3 [mm]``, ``spacing: vec3 [mm]``, ``z0: int`` (grid z
    index of the launch's first row), ``zw: int`` (row of ``field`` it is written to: ``z0``
    for a whole-grid array, 0 for a brick's own array), ``inv_cell: vec3 [1/mm]``,
    ``level: float``, ``terms: array2d``, ``size: vec3 [mm]`` (domain), ``mesh:
    uint64``, ``sdf_scale: float [1/mm]``, ``xaxis: array vec4`` (:func:`axis_table_kernel`
    of the grid's columns where :func:`sweeps_table`, else unread); output ``field: array3d
    float32 [z, y, x]``.
    Values within ``1e-3 * sdf_scale * h`` of zero are set to that (void), so no mesh vertex
    lands on a node and no two vertices coincide.

    One thread per node, launched over ``field.shape``; with ``rows``, one thread per (z, y)
    row sweeping x, launched over ``(nz, ny, 1)`` (:func:`sweep_end`; the CPU's form: the same
    values, the row's y and z terms computed once, and a separable surface's x terms read from
    ``xaxis``, so a node costs a few products instead of its sines).
    """
    surf = SURFACES[surface]
    solid = KINDS[kind]
    sdf = DOMAINS[domain]
    table = sweeps_table(surface, rows)
    combine = SEPARABLE.get(surface)

    @wp.kernel(module="unique")
    def solid_field(
        origin: wp.vec3,
        spacing: wp.vec3,
        z0: int,
        zw: int,
        inv_cell: wp.vec3,
        level: float,
        terms: wp.array2d(dtype=float),
        size: wp.vec3,
        mesh: wp.uint64,
        sdf_scale: float,
        xaxis: wp.array(dtype=wp.vec4),
        field: wp.array3d(dtype=float),
    ):
        t, j, k0 = wp.tid()
        if wp.static(table):
            ay, az = row_axis_terms(t + z0, j, origin, spacing, inv_cell)
            for k in range(field.shape[2]):
                p = node_position(t + z0, j, k, origin, spacing)
                f = wp.static(solid)(wp.static(combine)(xaxis[k], ay, az), level)
                field[t + zw, j, k] = close_against(
                    f, wp.static(sdf)(p, size, mesh), sdf_scale, spacing[0]
                )
        else:
            for k in range(k0, wp.static(sweep_end(rows))(k0, field.shape[2])):
                p = node_position(t + z0, j, k, origin, spacing)
                q = wp.cw_mul(p, inv_cell) * TWO_PI
                f = wp.static(solid)(wp.static(surf)(q, terms), level)
                field[t + zw, j, k] = close_against(
                    f, wp.static(sdf)(p, size, mesh), sdf_scale, spacing[0]
                )

    return solid_field


@functools.cache
def surface_values_kernel(surface: str):
    """Kernel writing raw ``phi(q)`` on a grid (unit-cell sampling for calibration).

    Parameters: ``origin: vec3 [mm]``, ``spacing: vec3 [mm]``, ``inv_cell: vec3 [1/mm]``,
    ``terms: array2d``; output ``values: array3d float32 [z, y, x]``.
    """
    surf = SURFACES[surface]

    @wp.kernel(module="unique")
    def surface_values(
        origin: wp.vec3,
        spacing: wp.vec3,
        inv_cell: wp.vec3,
        terms: wp.array2d(dtype=float),
        values: wp.array3d(dtype=float),
    ):
        i, j, k = wp.tid()
        p = node_position(i, j, k, origin, spacing)
        values[i, j, k] = wp.static(surf)(wp.cw_mul(p, inv_cell) * TWO_PI, terms)

    return surface_values


@wp.func
def smooth_fraction(f: float, grad: float, h: float) -> float:
    """Solid fraction of a node's voxel for a solid function ``f`` with slope ``grad``.

    The level set crosses the voxel linearly: the fraction is ``0.5 - f / (|grad f| h)``,
    clamped to [0, 1]; exactly 0.5 on the surface. Second-order accurate for smooth surfaces
    and independent of whether nodes happen to lie on the surface.
    """
    if grad <= 0.0:
        if f <= 0.0:
            return 1.0
        return 0.0
    return wp.clamp(0.5 - f / (grad * h), 0.0, 1.0)


@wp.func
def central_slope(field: wp.array3d(dtype=float), i: int, j: int, k: int, h: float) -> float:
    """|grad field| at node [i, j, k] by central differences (one-sided at the grid's edge)."""
    nz = field.shape[0]
    ny = field.shape[1]
    nx = field.shape[2]
    i0 = wp.max(i - 1, 0)
    i1 = wp.min(i + 1, nz - 1)
    j0 = wp.max(j - 1, 0)
    j1 = wp.min(j + 1, ny - 1)
    k0 = wp.max(k - 1, 0)
    k1 = wp.min(k + 1, nx - 1)
    gz = (field[i1, j, k] - field[i0, j, k]) / (float(i1 - i0) * h)
    gy = (field[i, j1, k] - field[i, j0, k]) / (float(j1 - j0) * h)
    gx = (field[i, j, k1] - field[i, j, k0]) / (float(k1 - k0) * h)
    return wp.sqrt(gx * gx + gy * gy + gz * gz)


@functools.cache
def porosity_counts_kernel(domain: str):
    """Kernel summing the domain's and the solid's volume fractions, one thread per (z, y) row.

    Parameters: ``field: array3d float32``, ``origin: vec3 [mm]``, ``spacing: vec3 [mm]``
    (isotropic), ``z0, zw: int`` (grid z index and ``field`` row of the launch's first row),
    ``size: vec3 [mm]``, ``mesh: uint64``;
    output ``counts: array float64 (2,)``
    accumulating ``[domain volume, solid volume]`` in voxels. Each node contributes the fraction
    of its voxel inside the domain (from the exact signed distance) and inside the solid (from
    :func:`smooth_fraction` of the field), so the ratio converges like the mesh's volume.
    """
    sdf = DOMAINS[domain]

    @wp.kernel(module="unique")
    def porosity_counts(
        field: wp.array3d(dtype=float),
        origin: wp.vec3,
        spacing: wp.vec3,
        z0: int,
        zw: int,
        size: wp.vec3,
        mesh: wp.uint64,
        counts: wp.array(dtype=wp.float64),
    ):
        t, j = wp.tid()
        i = t + zw
        h = spacing[0]
        inside = wp.float64(0.0)
        solid = wp.float64(0.0)
        for k in range(field.shape[2]):
            p = node_position(t + z0, j, k, origin, spacing)
            inside += wp.float64(smooth_fraction(wp.static(sdf)(p, size, mesh), 1.0, h))
            solid += wp.float64(
                smooth_fraction(field[i, j, k], central_slope(field, i, j, k, h), h)
            )
        wp.atomic_add(counts, 0, inside)
        wp.atomic_add(counts, 1, solid)

    return porosity_counts


@functools.cache
def lattice_terms_kernel(surface: str, kind: str, domain: str, rows: bool = False):
    """Kernel writing the two terms of the solid function apart: ``kind(phi(q), 0)`` and the
    domain's signed distance (mm), so the solid function at any level can be formed from them.

    Parameters: as :func:`solid_field_kernel` without ``level`` and ``sdf_scale`` (``origin``,
    ``spacing``, ``z0``, ``zw``, ``inv_cell``, ``terms``, ``size``, ``mesh``, ``xaxis``);
    outputs ``lattice: array3d float32`` and ``distance: array3d float32 [mm]``. ``lattice -
    level`` is bitwise the solid kind's value at ``level``. ``rows``: one thread per (z, y)
    row, as :func:`solid_field_kernel`'s.
    """
    surf = SURFACES[surface]
    solid = KINDS[kind]
    sdf = DOMAINS[domain]
    table = sweeps_table(surface, rows)
    combine = SEPARABLE.get(surface)

    @wp.kernel(module="unique")
    def lattice_terms(
        origin: wp.vec3,
        spacing: wp.vec3,
        z0: int,
        zw: int,
        inv_cell: wp.vec3,
        terms: wp.array2d(dtype=float),
        size: wp.vec3,
        mesh: wp.uint64,
        xaxis: wp.array(dtype=wp.vec4),
        lattice: wp.array3d(dtype=float),
        distance: wp.array3d(dtype=float),
    ):
        t, j, k0 = wp.tid()
        if wp.static(table):
            ay, az = row_axis_terms(t + z0, j, origin, spacing, inv_cell)
            for k in range(lattice.shape[2]):
                p = node_position(t + z0, j, k, origin, spacing)
                phi = wp.static(combine)(xaxis[k], ay, az)
                lattice[t + zw, j, k] = wp.static(solid)(phi, 0.0)
                distance[t + zw, j, k] = wp.static(sdf)(p, size, mesh)
        else:
            for k in range(k0, wp.static(sweep_end(rows))(k0, lattice.shape[2])):
                p = node_position(t + z0, j, k, origin, spacing)
                q = wp.cw_mul(p, inv_cell) * TWO_PI
                lattice[t + zw, j, k] = wp.static(solid)(wp.static(surf)(q, terms), 0.0)
                distance[t + zw, j, k] = wp.static(sdf)(p, size, mesh)

    return lattice_terms


@wp.func
def field_at_level(
    lattice: wp.array3d(dtype=float),
    distance: wp.array3d(dtype=float),
    i: int,
    j: int,
    k: int,
    level: float,
    sdf_scale: float,
    h: float,
) -> float:
    """The solid function at ``level`` from its two terms: bitwise ``solid_field_kernel``'s."""
    return close_against(lattice[i, j, k] - level, distance[i, j, k], sdf_scale, h)


@functools.cache
def field_from_terms_kernel(rows: bool = False):
    """Kernel writing the solid function at ``level`` from its two terms, bitwise
    ``solid_field_kernel``'s (``field`` may be ``lattice`` itself: each node reads and writes
    only its own values).

    Parameters: ``lattice, distance: array3d float32`` (:func:`lattice_terms_kernel`), ``z0,
    zw: int`` as the other launches over z slabs (``z0`` unused), ``level: float``,
    ``sdf_scale: float [1/mm]``, ``h: float [mm]``; output ``field: array3d float32``.
    ``rows``: one thread per (z, y) row, as :func:`solid_field_kernel`'s (the CPU's form: a
    thread per node costs more than its work).
    """

    @wp.kernel(module="unique")
    def field_from_terms(
        lattice: wp.array3d(dtype=float),
        distance: wp.array3d(dtype=float),
        z0: int,
        zw: int,
        level: float,
        sdf_scale: float,
        h: float,
        field: wp.array3d(dtype=float),
    ):
        t, j, k0 = wp.tid()
        i = t + zw
        for k in range(k0, wp.static(sweep_end(rows))(k0, field.shape[2])):
            field[i, j, k] = field_at_level(lattice, distance, i, j, k, level, sdf_scale, h)

    return field_from_terms


@wp.func
def _fraction3(
    lattice: wp.array3d(dtype=float),
    distance: wp.array3d(dtype=float),
    i: int,
    j: int,
    k: int,
    levels: wp.vec3,
    sdf_scale: float,
    h: float,
) -> wp.vec3:
    """:func:`smooth_fraction` of node ``[i, j, k]`` at three levels, with
    :func:`central_slope`'s stencil (each term read once for the three levels)."""
    nz = lattice.shape[0]
    ny = lattice.shape[1]
    nx = lattice.shape[2]
    i0 = wp.max(i - 1, 0)
    i1 = wp.min(i + 1, nz - 1)
    j0 = wp.max(j - 1, 0)
    j1 = wp.min(j + 1, ny - 1)
    k0 = wp.max(k - 1, 0)
    k1 = wp.min(k + 1, nx - 1)
    a = lattice[i, j, k]
    d = distance[i, j, k]
    az0 = lattice[i0, j, k]
    dz0 = distance[i0, j, k]
    az1 = lattice[i1, j, k]
    dz1 = distance[i1, j, k]
    ay0 = lattice[i, j0, k]
    dy0 = distance[i, j0, k]
    ay1 = lattice[i, j1, k]
    dy1 = distance[i, j1, k]
    ax0 = lattice[i, j, k0]
    dx0 = distance[i, j, k0]
    ax1 = lattice[i, j, k1]
    dx1 = distance[i, j, k1]
    hz = float(i1 - i0) * h
    hy = float(j1 - j0) * h
    hx = float(k1 - k0) * h
    out = wp.vec3(0.0, 0.0, 0.0)
    for m in range(3):
        c = levels[m]
        gz = (
            close_against(az1 - c, dz1, sdf_scale, h) - close_against(az0 - c, dz0, sdf_scale, h)
        ) / hz
        gy = (
            close_against(ay1 - c, dy1, sdf_scale, h) - close_against(ay0 - c, dy0, sdf_scale, h)
        ) / hy
        gx = (
            close_against(ax1 - c, dx1, sdf_scale, h) - close_against(ax0 - c, dx0, sdf_scale, h)
        ) / hx
        g = wp.sqrt(gx * gx + gy * gy + gz * gz)
        out[m] = smooth_fraction(close_against(a - c, d, sdf_scale, h), g, h)
    return out


@wp.kernel
def level_counts_kernel(
    lattice: wp.array3d(dtype=float),
    distance: wp.array3d(dtype=float),
    spacing: wp.vec3,
    z0: int,
    zw: int,
    levels: wp.vec3,
    sdf_scale: float,
    counts: wp.array(dtype=wp.float64),
):
    """``porosity_counts_kernel``'s volumes of the solid function at three levels at once, from
    its two terms (:func:`lattice_terms_kernel`), one thread per (z, y) row.

    Output ``counts: array float64 (4,)`` accumulates ``[domain volume, solid volume at
    levels[0], [1], [2]]`` in voxels; each is bitwise what ``porosity_counts_kernel`` adds for
    the field evaluated at that level. ``z0`` (grid row) is unused: the distance is stored.
    """
    t, j = wp.tid()
    i = t + zw
    h = spacing[0]
    inside = wp.float64(0.0)
    s0 = wp.float64(0.0)
    s1 = wp.float64(0.0)
    s2 = wp.float64(0.0)
    for k in range(lattice.shape[2]):
        inside += wp.float64(smooth_fraction(distance[i, j, k], 1.0, h))
        fr = _fraction3(lattice, distance, i, j, k, levels, sdf_scale, h)
        s0 += wp.float64(fr[0])
        s1 += wp.float64(fr[1])
        s2 += wp.float64(fr[2])
    wp.atomic_add(counts, 0, inside)
    wp.atomic_add(counts, 1, s0)
    wp.atomic_add(counts, 2, s1)
    wp.atomic_add(counts, 3, s2)


# --------------------------------------------- runs of one phase, and their connected pieces
# A phase (solid ``f <= 0`` or void ``f > 0``) is stored as runs along x of each (z, y) row;
# 6-connected pieces are runs joined by union-find where runs of the same phase in the rows
# below (y - 1) and behind (z - 1) share a column. Runs are numbered in raster order, and a
# union keeps the smaller number as the root, so each piece's root is its first run in raster
# order (the order SciPy's ``ndimage.label`` numbers pieces in).


@wp.func
def in_phase(v: float, phase: int) -> bool:
    """Whether a node of value ``v`` is in ``phase``: 1 solid (``v <= 0``), 0 void."""
    return (v <= 0.0) == (phase == 1)


@wp.kernel
def phase_runs_kernel(
    field: wp.array3d(dtype=float),
    phase: int,
    z0: int,
    zw: int,
    first: wp.array2d(dtype=int),
    emit: int,
    counts: wp.array2d(dtype=int),
    starts: wp.array(dtype=int),
    ends: wp.array(dtype=int),
):
    """Runs of ``phase`` along each (z, y) row: with ``emit`` 0, their number per row into
    ``counts``; with ``emit`` 1, each run's first and one-past-last x into ``starts`` /
    ``ends`` from the row's ``first`` index. ``z0`` is unused (slab launch parameters)."""
    t, j = wp.tid()
    i = t + zw
    nx = field.shape[2]
    n = int(0)  # noqa: UP018
    out = int(0)  # noqa: UP018
    if emit != 0:
        out = first[i, j]
    inside = bool(False)  # noqa: UP018 -- a Warp bool the loop reassigns
    for k in range(nx):
        now = in_phase(field[i, j, k], phase)
        if now and not inside:
            if emit != 0:
                starts[out + n] = k
            n += 1
        if inside and not now and emit != 0:
            ends[out + n - 1] = k
        inside = now
    if inside and emit != 0:
        ends[out + n - 1] = nx
    if emit == 0:
        counts[i, j] = n


@wp.struct
class PhaseRuns:
    """A phase's runs along x (:func:`phase_runs_kernel`'s output): ``first``, ``counts``
    ``(nz, ny) int32`` each row's first run and number of runs, ``starts``, ``ends`` ``(R,)
    int32`` each run's first x and one past its last."""

    first: wp.array2d(dtype=int)
    counts: wp.array2d(dtype=int)
    starts: wp.array(dtype=int)
    ends: wp.array(dtype=int)


@wp.kernel
def gap_runs_kernel(
    runs: PhaseRuns,
    nx: int,
    z0: int,
    zw: int,
    first: wp.array2d(dtype=int),
    emit: int,
    counts: wp.array2d(dtype=int),
    starts: wp.array(dtype=int),
    ends: wp.array(dtype=int),
):
    """The other phase's runs of each (z, y) row of ``nx`` nodes: the gaps between ``runs``
    (the rows of the two phases alternate), with ``emit`` and the outputs as in
    :func:`phase_runs_kernel`. ``z0`` is unused (slab launch parameters)."""
    t, j = wp.tid()
    i = t + zw
    r0 = runs.first[i, j]
    n = int(0)  # noqa: UP018
    out = int(0)  # noqa: UP018
    if emit != 0:
        out = first[i, j]
    x = int(0)  # noqa: UP018 -- the end of the run before
    for r in range(r0, r0 + runs.counts[i, j]):
        if runs.starts[r] > x:
            if emit != 0:
                starts[out + n] = x
                ends[out + n] = runs.starts[r]
            n += 1
        x = runs.ends[r]
    if x < nx:
        if emit != 0:
            starts[out + n] = x
            ends[out + n] = nx
        n += 1
    if emit == 0:
        counts[i, j] = n


@wp.func
def find_root(parent: wp.array(dtype=int), r: int) -> int:
    """Root of run ``r``, halving the path (each visited run then points to its grandparent)."""
    x = int(r)
    while parent[x] != x:
        g = parent[parent[x]]
        parent[x] = g
        x = g
    return x


@wp.func
def unite(parent: wp.array(dtype=int), a: int, b: int):
    """Join the pieces of runs ``a`` and ``b``; the smaller root stays the root."""
    ra = find_root(parent, a)
    rb = find_root(parent, b)
    if ra < rb:
        parent[rb] = ra
    elif rb < ra:
        parent[ra] = rb


@wp.func
def unite_rows(
    starts: wp.array(dtype=int),
    ends: wp.array(dtype=int),
    parent: wp.array(dtype=int),
    a0: int,
    a1: int,
    b0: int,
    b1: int,
):
    """Join runs ``a0 .. a1 - 1`` of one row with the runs ``b0 .. b1 - 1`` of a neighbouring
    row that share a column with them (one sweep of both sorted lists)."""
    p = int(a0)
    q = int(b0)
    while p < a1 and q < b1:
        if starts[p] < ends[q] and starts[q] < ends[p]:
            unite(parent, p, q)
        if ends[p] < ends[q]:
            p += 1
        else:
            q += 1


@wp.kernel
def unite_runs_kernel(
    runs: PhaseRuns,
    z0: int,
    zw: int,
    parent: wp.array(dtype=int),
):
    """One thread per z plane ``zw + t``: its rows' runs joined to the row below (y - 1) and,
    except on the launch's first plane, to the plane behind (z - 1). A launch touches only
    the runs of its own planes, so z slabs run in parallel; the slabs' first planes are
    joined afterwards (:func:`unite_planes_kernel`). ``z0`` is unused."""
    t = wp.tid()
    i = t + zw
    for j in range(runs.first.shape[1]):
        a0 = runs.first[i, j]
        a1 = a0 + runs.counts[i, j]
        if a1 > a0:
            if j > 0:
                unite_rows(runs.starts, runs.ends, parent, a0, a1, runs.first[i, j - 1], a0)
            if t > 0:
                b0 = runs.first[i - 1, j]
                b1 = b0 + runs.counts[i - 1, j]
                unite_rows(runs.starts, runs.ends, parent, a0, a1, b0, b1)


@wp.kernel
def unite_planes_kernel(
    runs: PhaseRuns,
    planes: wp.array(dtype=int),
    parent: wp.array(dtype=int),
):
    """Join the runs of each plane in ``planes`` to the plane behind it (z - 1)."""
    i = planes[wp.tid()]
    for j in range(runs.first.shape[1]):
        a0 = runs.first[i, j]
        a1 = a0 + runs.counts[i, j]
        b0 = runs.first[i - 1, j]
        unite_rows(runs.starts, runs.ends, parent, a0, a1, b0, b0 + runs.counts[i - 1, j])


@wp.kernel
def set_runs_kernel(
    runs: PhaseRuns,
    z0: int,
    zw: int,
    flagged: wp.array(dtype=wp.uint8),
    sign: float,
    field: wp.array3d(dtype=float),
):
    """Per (z, y) row: the nodes of its ``flagged`` runs set to ``sign * max(|f|, 1e-6)``
    (void for ``sign`` 1, solid for -1). ``z0`` is unused."""
    t, j = wp.tid()
    i = t + zw
    r0 = runs.first[i, j]
    for r in range(r0, r0 + runs.counts[i, j]):
        if flagged[r] != wp.uint8(0):
            for k in range(runs.starts[r], runs.ends[r]):
                field[i, j, k] = sign * wp.max(wp.abs(field[i, j, k]), 1.0e-6)


@wp.kernel
def label_runs_kernel(
    runs: PhaseRuns,
    z0: int,
    zw: int,
    labels: wp.array(dtype=int),
    base: int,
    out: wp.array3d(dtype=int),
):
    """Per (z, y) row ``zw + t``: the nodes of each run set to the run's label in ``out``'s row
    ``zw + t - base`` (the other nodes are left as they are). ``z0`` is unused."""
    t, j = wp.tid()
    i = t + zw
    r0 = runs.first[i, j]
    for r in range(r0, r0 + runs.counts[i, j]):
        for k in range(runs.starts[r], runs.ends[r]):
            out[i - base, j, k] = labels[r]


@wp.func
def _contact(
    p: int,
    q: int,
    state: wp.vec3i,
    emit: int,
    out: int,
    solid_labels: wp.array(dtype=int),
    void_labels: wp.array(dtype=int),
    flagged: wp.array(dtype=wp.uint8),
    near: wp.array(dtype=wp.uint8),
    pair_solid: wp.array(dtype=int),
    pair_void: wp.array(dtype=int),
) -> wp.vec3i:
    """One contact of solid run ``p`` with void run ``q`` (:func:`piece_contacts_kernel`);
    ``state`` is [pairs so far, the last pair's solid and void labels]."""
    if flagged[q] != wp.uint8(0):
        if emit == 0:
            near[p] = wp.uint8(1)
        return state
    s = solid_labels[p]
    v = void_labels[q]
    if s == state[1] and v == state[2]:
        return state
    if emit != 0:
        pair_solid[out + state[0]] = s
        pair_void[out + state[0]] = v
    return wp.vec3i(state[0] + 1, s, v)


@wp.kernel
def piece_contacts_kernel(
    solid: PhaseRuns,
    pores: PhaseRuns,
    z0: int,
    zw: int,
    solid_labels: wp.array(dtype=int),
    void_labels: wp.array(dtype=int),
    flagged: wp.array(dtype=wp.uint8),
    first: wp.array2d(dtype=int),
    emit: int,
    counts: wp.array2d(dtype=int),
    near: wp.array(dtype=wp.uint8),
    pair_solid: wp.array(dtype=int),
    pair_void: wp.array(dtype=int),
):
    """Face contacts of the solid runs of row ``(zw + t, j)`` with the void runs ``pores``:
    along x in the row (the two phases' runs alternate, so a run's neighbours are the void runs
    just before and after it) and in the four rows beside it (runs sharing a column, one sweep
    of both sorted lists). A contact with a void run ``flagged`` marks the solid run in
    ``near`` (with ``emit`` 0); any other adds the pair (solid label, void label), skipped
    where it equals the row's previous pair: with ``emit`` 0 their number per row into
    ``counts``, with ``emit`` 1 the pairs from the row's ``first`` index into ``pair_solid`` /
    ``pair_void``. Each thread writes only its own row's runs and pairs. ``z0`` is unused
    (slab launch parameters)."""
    t, j = wp.tid()
    i = t + zw
    nz = solid.first.shape[0]
    ny = solid.first.shape[1]
    a0 = solid.first[i, j]
    a1 = a0 + solid.counts[i, j]
    out = int(0)  # noqa: UP018
    if emit != 0:
        out = first[i, j]
    state = wp.vec3i(0, -1, -1)
    for side in range(5):
        ii = i
        jj = j
        if side == 1:
            jj = j - 1
        elif side == 2:
            jj = j + 1
        elif side == 3:
            ii = i - 1
        elif side == 4:
            ii = i + 1
        if a1 > a0 and ii >= 0 and ii < nz and jj >= 0 and jj < ny:
            b0 = pores.first[ii, jj]
            b1 = b0 + pores.counts[ii, jj]
            if side == 0:
                shift = int(-1)  # noqa: UP018 -- run k is after void run k - 1 ...
                if b1 > b0:
                    if pores.starts[b0] == 0:
                        shift = 0  # ... or k, where the row starts with void
                for p in range(a0, a1):
                    before = b0 + p - a0 + shift
                    for q in range(wp.max(before, b0), wp.min(before + 2, b1)):
                        state = _contact(
                            p, q, state, emit, out, solid_labels, void_labels, flagged, near,
                            pair_solid, pair_void,
                        )  # fmt: skip
            else:
                p = int(a0)
                q = int(b0)
                while p < a1 and q < b1:
                    if pores.starts[q] < solid.ends[p] and solid.starts[p] < pores.ends[q]:
                        state = _contact(
                            p, q, state, emit, out, solid_labels, void_labels, flagged, near,
                            pair_solid, pair_void,
                        )  # fmt: skip
                    if solid.ends[p] < pores.ends[q]:
                        p += 1
                    else:
                        q += 1
    if emit == 0:
        counts[i, j] = state[0]
