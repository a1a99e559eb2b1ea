"""Domain signed-distance functions (mm, negative inside) and the registry ``DOMAINS``.

Every domain function has the signature ``sdf(p: wp.vec3, size: wp.vec3, mesh: wp.uint64) -> float``
with ``p`` in mm in the domain's frame; the domain occupies ``[0, size]`` on each axis (its
bounding box). ``mesh`` is a Warp mesh id, read only by mesh domains.
"""

import warp as wp


@wp.func
def unbounded(p: wp.vec3, size: wp.vec3, mesh: wp.uint64) -> float:
    """No boundary: every point is deep inside (used to sample unit cells)."""
    return -1.0e30


@wp.func
def box(p: wp.vec3, size: wp.vec3, mesh: wp.uint64) -> float:
    """Box ``[0, size]``: exact signed distance."""
    h = size * 0.5
    d = wp.vec3(wp.abs(p[0] - h[0]) - h[0], wp.abs(p[1] - h[1]) - h[1], wp.abs(p[2] - h[2]) - h[2])
    outside = wp.length(wp.vec3(wp.max(d[0], 0.0), wp.max(d[1], 0.0), wp.max(d[2], 0.0)))
    return outside + wp.min(wp.max(d[0], wp.max(d[1], d[2])), 0.0)


@wp.func
def cylinder(p: wp.vec3, size: wp.vec3, mesh: wp.uint64) -> float:
    """Cylinder along z of diameter ``size[0]`` and height ``size[2]``: exact signed distance."""
    r = size[0] * 0.5
    hz = size[2] * 0.5
    dr = wp.length(wp.vec2(p[0] - r, p[1] - r)) - r
    dz = wp.abs(p[2] - hz) - hz
    outside = wp.length(wp.vec2(wp.max(dr, 0.0), wp.max(dz, 0.0)))
    return outside + wp.min(wp.max(dr, dz), 0.0)


@wp.func
def sphere(p: wp.vec3, size: wp.vec3, mesh: wp.uint64) -> float:
    """Sphere of diameter ``size[0]`` centred in its bounding box: exact signed distance."""
    r = size[0] * 0.5
    return wp.length(p - wp.vec3(r, r, r)) - r


@wp.func
def mesh(p: wp.vec3, size: wp.vec3, mesh: wp.uint64) -> float:
    """Closed triangle mesh (a Warp mesh in the domain's frame): signed distance to its surface.

    The sign comes from the angle-weighted pseudo-normal (robust for watertight meshes without
    self-intersections, which the caller checks).
    """
    q = wp.mesh_query_point_sign_normal(mesh, p, 1.0e6, 1.0e-3)
    if not q.result:
        return 1.0e6
    closest = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
    return q.sign * wp.length(p - closest)


@wp.func
def mesh_grid(p: wp.vec3, size: wp.vec3, mesh: wp.uint64) -> float:
    """A mesh domain's signed distance at a grid node, read from its distance volume (``mesh`` is
    a Warp volume id, see :func:`mesh_distance_kernel`): exact within the volume's band, the
    band's value with the node's side beyond it."""
    u = wp.volume_world_to_index(mesh, p)
    return wp.volume_lookup_f(mesh, int(wp.round(u[0])), int(wp.round(u[1])), int(wp.round(u[2])))


DOMAINS = {
    "unbounded": unbounded,
    "box": box,
    "cylinder": cylinder,
    "sphere": sphere,
    "mesh": mesh,
    "mesh_grid": mesh_grid,
}
"""Domain name -> Warp signed-distance function (``mesh_grid``: a mesh domain on the grid its
distance volume was made for)."""


@wp.func
def node_position_mm(i: int, j: int, k: int, origin: wp.vec3, spacing: wp.vec3) -> wp.vec3:
    """Position in mm of grid node ``[i, j, k]`` (z, y, x indices)."""
    return wp.vec3(
        origin[0] + float(k) * spacing[0],
        origin[1] + float(j) * spacing[1],
        origin[2] + float(i) * spacing[2],
    )


@wp.func
def _row_start(origin: wp.vec3, spacing: wp.vec3, i: int, j: int, jitter: wp.vec2) -> wp.vec3:
    """Where the ray of grid row ``(i, j)`` starts: a voxel before the grid's first node, off
    the row by ``jitter`` (a small fraction of a voxel), so it meets no edge or vertex of the
    mesh."""
    return wp.vec3(
        origin[0] - spacing[0],
        origin[1] + float(j) * spacing[1] + jitter[0],
        origin[2] + float(i) * spacing[2] + jitter[1],
    )


@wp.kernel
def row_crossings_kernel(
    mesh: wp.uint64,
    origin: wp.vec3,
    spacing: wp.vec3,
    z0: int,
    zw: int,
    length: float,
    jitter: wp.vec2,
    offsets: wp.array2d(dtype=int),
    fill: int,
    counts: wp.array2d(dtype=int),
    crossings: wp.array(dtype=float),
):
    """Where each grid row's ray along +x crosses the mesh, one thread per (z, y) row.

    Parameters: ``mesh`` (Warp mesh id), ``origin, spacing: vec3 [mm]``, ``z0`` (grid row of the
    launch's first row), ``zw`` (its row in ``offsets`` / ``counts``), ``length`` (ray length,
    mm), ``jitter: vec2 [mm]`` (y, z offset of the rays), ``offsets: array2d int`` (first
    crossing of each row in ``crossings``, read when ``fill``), ``fill: int``; outputs
    ``counts: array2d int`` (crossings per row) and, with ``fill``, ``crossings: array float``
    (x in mm, increasing along each row). Run once to count, once to fill.
    """
    t, j = wp.tid()
    r = t + zw
    start = _row_start(origin, spacing, t + z0, j, jitter)
    direction = wp.vec3(1.0, 0.0, 0.0)
    travelled = float(0.0)  # noqa: UP018 - a dynamic variable for Warp
    n = int(0)  # noqa: UP018 - a dynamic variable for Warp
    # past each crossing by more than the float32 rounding of x (so the ray always moves on);
    # crossings closer than this (1e-4 voxel) are one
    step = wp.max(1.0e-4 * spacing[0], 1.0e-6 * (wp.abs(start[0]) + length))
    while travelled < length:
        q = wp.mesh_query_ray(mesh, start + direction * travelled, direction, length - travelled)
        if not q.result:
            break
        travelled = travelled + q.t
        if fill != 0:
            crossings[offsets[r, j] + n] = start[0] + travelled
        n += 1
        travelled = travelled + step  # past this crossing (a shared edge is crossed once)
    counts[r, j] = n


@wp.kernel
def near_blocks_kernel(
    mesh: wp.uint64,
    origin: wp.vec3,
    spacing: wp.vec3,
    z0: int,
    zw: int,
    block: int,
    reach: float,
    first: int,
    rows: int,
    near: wp.array3d(dtype=wp.uint8),
):
    """Which ``block^3`` blocks of grid nodes may hold a node within the band, one thread per
    block: 1 where the mesh comes within ``reach`` mm (band + the block's half-diagonal) of the
    block's centre. ``zw``: the launch's first block row in ``near`` (``z0`` unused);
    ``first``: grid row of block row 0; ``rows``: node rows covered from ``first``.
    """
    t, bj, bk = wp.tid()
    bi = t + zw
    i0 = first + bi * block
    i1 = wp.min(i0 + block, first + rows) - 1
    c = wp.vec3(
        origin[0] + (float(bk * block) + 0.5 * float(block - 1)) * spacing[0],
        origin[1] + (float(bj * block) + 0.5 * float(block - 1)) * spacing[1],
        origin[2] + 0.5 * float(i0 + i1) * spacing[2],
    )
    q = wp.mesh_query_point_no_sign(mesh, c, reach)
    near[bi, bj, bk] = wp.uint8(1) if q.result else wp.uint8(0)


@wp.kernel
def mesh_distance_kernel(
    mesh: wp.uint64,
    origin: wp.vec3,
    spacing: wp.vec3,
    z0: int,
    zw: int,
    band: float,
    offsets: wp.array2d(dtype=int),
    counts: wp.array2d(dtype=int),
    crossings: wp.array(dtype=float),
    near: wp.array3d(dtype=wp.uint8),
    block: int,
    jitter_reach: float,
    volume: wp.uint64,
):
    """A mesh domain's signed distance at every node of some grid rows, into a Warp volume.

    The node's side comes from the parity of its row's crossings before it
    (:func:`row_crossings_kernel`), or, within ``jitter_reach`` of the mesh (where the row's ray
    passes too close to tell), from the angle-weighted pseudo-normal as :func:`mesh`. Within
    ``band`` mm of the mesh the distance is exact (closest point); beyond it the value is
    ``-band`` inside, ``band`` outside. A point query bounded by ``band`` is made only for nodes
    of blocks the mesh comes near (:func:`near_blocks_kernel`), and a few rays per row, where
    :func:`mesh` makes an unbounded query per node and per evaluation. Parameters as
    :func:`row_crossings_kernel`, ``band: float [mm]``, ``near`` and ``block`` (the blocks),
    ``jitter_reach: float [mm]``,
    ``volume`` (id of a volume allocated over the rows, index ``(k, j, i)`` for node
    ``[i, j, k]``).
    """
    t, j, k = wp.tid()
    i = t + z0
    r = t + zw
    p = node_position_mm(i, j, k, origin, spacing)
    d = band
    found = False
    before = int(0)  # noqa: UP018 - a dynamic variable for Warp
    first = offsets[r, j]
    for c in range(counts[r, j]):
        if crossings[first + c] < p[0]:
            before += 1
    side = float(1.0)  # noqa: UP018 - a dynamic variable for Warp
    if before % 2 == 1:
        side = -1.0
    if near[r // block, j // block, k // block] != wp.uint8(0):
        q = wp.mesh_query_point_no_sign(mesh, p, band)
        if q.result:
            closest = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
            d = side * wp.length(p - closest)
            found = True
            if wp.length(p - closest) < jitter_reach:  # the row's ray passes too close
                s = wp.mesh_query_point_sign_normal(mesh, p, band, 1.0e-3)
                d = s.sign * wp.length(p - closest)
    if not found:
        d = side * band
    wp.volume_store_f(volume, k, j, i, d)
