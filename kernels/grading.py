"""Kernels for graded, hybrid and hierarchical TPMS lattices.

Spatially varying inputs are *maps*: 3-D arrays indexed ``[z, y, x]`` with an origin (x, y, z) in
mm and an inverse voxel size per axis (x, y, z) in 1/mm, sampled trilinearly and clamped at their
edges. A porosity map gives the target void fraction at every point; the level comes from the
surface's porosity->level table (``table``: level at porosity ``k / (len - 1)``). A *phase map*
(vec3 per node) gives the lattice coordinate in cells, ``u``, so ``q = 2 pi u``; grading the cell
size means integrating ``1 / a`` along each axis, which keeps the surface continuous.
"""

import functools
import math
from typing import Any

import warp as wp

from kernels.domains import DOMAINS
from kernels.fields import close_against, node_position
from kernels.surfaces import KINDS, SURFACES

TWO_PI = 2.0 * math.pi


@wp.func
def _map_coords(m_shape: wp.vec3i, p: wp.vec3, origin: wp.vec3, inv_voxel: wp.vec3) -> wp.vec3:
    u = wp.cw_mul(p - origin, inv_voxel)
    return wp.vec3(
        wp.clamp(u[0], 0.0, float(m_shape[2] - 1)),
        wp.clamp(u[1], 0.0, float(m_shape[1] - 1)),
        wp.clamp(u[2], 0.0, float(m_shape[0] - 1)),
    )


@wp.func
def sample_map(m: wp.array3d(dtype=Any), p: wp.vec3, origin: wp.vec3, inv_voxel: wp.vec3):
    """Trilinear sample of a map (scalar or vector values) at ``p`` (mm), clamped to its extent.
    A one-value map is that value (what the interpolation gives it, bitwise: every weight is
    0 or 1)."""
    if m.shape[0] == 1 and m.shape[1] == 1 and m.shape[2] == 1:
        return m[0, 0, 0]
    u = _map_coords(wp.vec3i(m.shape[0], m.shape[1], m.shape[2]), p, origin, inv_voxel)
    x0 = wp.min(int(wp.floor(u[0])), m.shape[2] - 1)
    y0 = wp.min(int(wp.floor(u[1])), m.shape[1] - 1)
    z0 = wp.min(int(wp.floor(u[2])), m.shape[0] - 1)
    x1 = wp.min(x0 + 1, m.shape[2] - 1)
    y1 = wp.min(y0 + 1, m.shape[1] - 1)
    z1 = wp.min(z0 + 1, m.shape[0] - 1)
    fx = u[0] - float(x0)
    fy = u[1] - float(y0)
    fz = u[2] - float(z0)
    c00 = wp.lerp(m[z0, y0, x0], m[z0, y0, x1], fx)
    c01 = wp.lerp(m[z0, y1, x0], m[z0, y1, x1], fx)
    c10 = wp.lerp(m[z1, y0, x0], m[z1, y0, x1], fx)
    c11 = wp.lerp(m[z1, y1, x0], m[z1, y1, x1], fx)
    return wp.lerp(wp.lerp(c00, c01, fy), wp.lerp(c10, c11, fy), fz)


@wp.func
def table_level(table: wp.array(dtype=float), porosity: float) -> float:
    """Level for ``porosity`` from a table sampled at porosity ``k / (n - 1)``."""
    n = table.shape[0]
    t = wp.clamp(porosity, 0.0, 1.0) * float(n - 1)
    k = wp.min(int(t), n - 2)
    return wp.lerp(table[k], table[k + 1], t - float(k))


@wp.func
def weight_x(p: wp.vec3, size: wp.vec3, position: float, width: float) -> float:
    """Logistic weight of the second surface, rising along x through ``position`` (mm)."""
    return 1.0 / (1.0 + wp.exp(-(p[0] - position) * 4.0 / width))


@wp.func
def weight_y(p: wp.vec3, size: wp.vec3, position: float, width: float) -> float:
    """Logistic weight rising along y."""
    return 1.0 / (1.0 + wp.exp(-(p[1] - position) * 4.0 / width))


@wp.func
def weight_z(p: wp.vec3, size: wp.vec3, position: float, width: float) -> float:
    """Logistic weight rising along z."""
    return 1.0 / (1.0 + wp.exp(-(p[2] - position) * 4.0 / width))


@wp.func
def weight_radial(p: wp.vec3, size: wp.vec3, position: float, width: float) -> float:
    """Logistic weight rising with the distance from the domain's z axis (core -> shell)."""
    r = wp.length(wp.vec2(p[0] - 0.5 * size[0], p[1] - 0.5 * size[1]))
    return 1.0 / (1.0 + wp.exp(-(r - position) * 4.0 / width))


BLEND_WEIGHTS = {"x": weight_x, "y": weight_y, "z": weight_z, "radial": weight_radial}
"""Transition direction -> weight function ``w(p, size, position, width)`` in [0, 1]; the
10-90 % rise takes about ``width`` mm."""


@functools.cache
def graded_field_kernel(
    surface: str,
    kind: str,
    domain: str,
    blend: tuple[str, str] | None = None,
    fractal: bool = False,
):
    """Kernel writing the solid function of a graded / hybrid / hierarchical lattice.

    ``blend = (surface2, direction)`` mixes in a second surface with the weight
    ``BLEND_WEIGHTS[direction]``; both solid functions are divided by their own scale (``norms``)
    before mixing, so the mix is a fair average. ``fractal`` adds ``amplitude * phi(ratio * q)``
    to the first surface (a finer TPMS carried by the coarse one).

    Parameters (in order): ``origin: vec3 [mm]``, ``spacing: vec3 [mm]``, ``z0, zw: int`` (grid z
    index and ``field`` row of the launch's first row); porosity map
    ``pmap, pmap_origin, pmap_inv``; porosity offset map ``omap, omap_origin, omap_inv``; phase map
    ``phase, phase_origin, phase_inv``; level tables ``table, table2``; ``norms: vec2``;
    ``blend_at: vec2`` (position, width mm); ``fractal_at: vec2`` (ratio, amplitude); ``terms``;
    ``size: vec3 [mm]``, ``mesh: uint64``, ``sdf_scale: float [1/mm]``, ``shell: float [mm]``;
    output ``field: array3d float32 [z, y, x]``.
    """
    surf = SURFACES[surface]
    solid = KINDS[kind]
    sdf = DOMAINS[domain]
    surf2 = SURFACES[blend[0]] if blend else surf
    weight = BLEND_WEIGHTS[blend[1]] if blend else weight_x
    use_blend = blend is not None

    @wp.kernel(module="unique")
    def graded_field(
        origin: wp.vec3,
        spacing: wp.vec3,
        z0: int,
        zw: int,
        pmap: wp.array3d(dtype=float),
        pmap_origin: wp.vec3,
        pmap_inv: wp.vec3,
        omap: wp.array3d(dtype=float),
        omap_origin: wp.vec3,
        omap_inv: wp.vec3,
        phase: wp.array3d(dtype=wp.vec3),
        phase_origin: wp.vec3,
        phase_inv: wp.vec3,
        table: wp.array(dtype=float),
        table2: wp.array(dtype=float),
        norms: wp.vec2,
        blend_at: wp.vec2,
        fractal_at: wp.vec2,
        terms: wp.array2d(dtype=float),
        size: wp.vec3,
        mesh: wp.uint64,
        sdf_scale: float,
        shell: float,
        field: wp.array3d(dtype=float),
    ):
        t, j, k = wp.tid()
        p = node_position(t + z0, j, k, origin, spacing)
        por = sample_map(pmap, p, pmap_origin, pmap_inv) + sample_map(
            omap, p, omap_origin, omap_inv
        )
        q = sample_map(phase, p, phase_origin, phase_inv) * TWO_PI
        phi = wp.static(surf)(q, terms)
        if wp.static(fractal):
            phi += fractal_at[1] * wp.static(surf)(q * fractal_at[0], terms)
        f = wp.static(solid)(phi, table_level(table, por))
        if wp.static(use_blend):
            f2 = wp.static(solid)(wp.static(surf2)(q, terms), table_level(table2, por))
            w = wp.static(weight)(p, size, blend_at[0], blend_at[1])
            f = ((1.0 - w) * f / norms[0] + w * f2 / norms[1]) * norms[0]
        d = wp.static(sdf)(p, size, mesh)
        if shell > 0.0 and p[2] > shell and p[2] < size[2] - shell:
            f = wp.min(f, (-d - shell) * sdf_scale)  # lateral skin; top and bottom stay open
        field[t + zw, j, k] = close_against(f, d, sdf_scale, spacing[0])

    return graded_field


@functools.cache
def region_porosity_kernel(domain: str):
    """Kernel summing, per region, domain volume, solid volume and target x domain volume.

    Regions are boxes of ``region_size`` mm from the domain's corner, counted ``(rx, ry, rz)``;
    ``sums`` is ``(rz * ry * rx, 3)`` float64. One thread per ``(z, y)`` row of nodes: it adds
    up a run of nodes in one region locally and adds the run to ``sums`` when the region
    changes (a few atomics per row: one atomic per node on a GPU queued 3e9 float64 atomics on
    a handful of addresses at 1024^3, 2.8 s on an H100). Parameters: ``field``, ``origin``,
    ``spacing``, ``z0, zw`` (grid z index and ``field`` row of the launch's first row),
    ``pmap, pmap_origin, pmap_inv`` (target porosity), ``region_size: vec3``, ``regions: vec3i``
    (x, y, z counts), ``size``, ``mesh``, ``whole`` (int); outputs ``sums`` and ``totals``
    (2,) float64. Fractions per node as in ``kernels.fields.porosity_counts_kernel``; with
    ``whole`` 1, ``totals`` also gets that kernel's ``[domain volume, solid volume]`` of the
    rows, bitwise (every node's solid fraction, in its order), so one pass gives both.
    """
    from kernels.fields import central_slope, smooth_fraction

    sdf = DOMAINS[domain]

    @wp.kernel(module="unique")
    def region_porosity(
        field: wp.array3d(dtype=float),
        origin: wp.vec3,
        spacing: wp.vec3,
        z0: int,
        zw: int,
        pmap: wp.array3d(dtype=float),
        pmap_origin: wp.vec3,
        pmap_inv: wp.vec3,
        region_size: wp.vec3,
        regions: wp.vec3i,
        size: wp.vec3,
        mesh: wp.uint64,
        shell: float,
        whole: int,
        sums: wp.array2d(dtype=wp.float64),
        totals: wp.array(dtype=wp.float64),
    ):
        t, j = wp.tid()
        i = t + zw
        h = spacing[0]
        run = int(-1)  # noqa: UP018 (a Warp int the loop may reassign)
        inside_sum = wp.float64(0.0)
        solid_sum = wp.float64(0.0)
        target_sum = wp.float64(0.0)
        inside_row = wp.float64(0.0)
        solid_row = wp.float64(0.0)
        for k in range(field.shape[2]):
            p = node_position(t + z0, j, k, origin, spacing)
            d = wp.static(sdf)(p, size, mesh)
            inside = smooth_fraction(d, 1.0, h)
            solid = float(0.0)  # noqa: UP018 (a Warp float the branch may reassign)
            if whole != 0 or inside > 0.0:
                solid = smooth_fraction(field[i, j, k], central_slope(field, i, j, k, h), h)
                inside_row += wp.float64(inside)
                solid_row += wp.float64(solid)
            if inside > 0.0:
                rx = wp.clamp(int(wp.floor(p[0] / region_size[0])), 0, regions[0] - 1)
                ry = wp.clamp(int(wp.floor(p[1] / region_size[1])), 0, regions[1] - 1)
                rz = wp.clamp(int(wp.floor(p[2] / region_size[2])), 0, regions[2] - 1)
                r = (rz * regions[1] + ry) * regions[0] + rx
                if r != run:
                    if run >= 0:
                        wp.atomic_add(sums, run, 0, inside_sum)
                        wp.atomic_add(sums, run, 1, solid_sum)
                        wp.atomic_add(sums, run, 2, target_sum)
                    run = r
                    inside_sum = wp.float64(0.0)
                    solid_sum = wp.float64(0.0)
                    target_sum = wp.float64(0.0)
                target = sample_map(pmap, p, pmap_origin, pmap_inv)
                if shell > 0.0 and p[2] > shell and p[2] < size[2] - shell and -d < shell:
                    target = 0.0  # the dense skin
                inside_sum += wp.float64(inside)
                solid_sum += wp.float64(solid)
                target_sum += wp.float64(target * inside)
        if run >= 0:
            wp.atomic_add(sums, run, 0, inside_sum)
            wp.atomic_add(sums, run, 1, solid_sum)
            wp.atomic_add(sums, run, 2, target_sum)
        if whole != 0:
            wp.atomic_add(totals, 0, inside_row)
            wp.atomic_add(totals, 1, solid_row)

    return region_porosity
