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


DISTANCE_HEADER = 16
"""Floats before the values in a mesh domain's distance grid (:func:`mesh_grid`): origin x, y,
z [mm], voxel [mm], band [mm], first row, rows, ny, nx, then unused."""


@wp.func
def mesh_grid(p: wp.vec3, size: wp.vec3, mesh: wp.uint64) -> float:
    """A mesh domain's signed distance at a grid node, read from its distance grid (``mesh`` is
    the address of a float32 buffer: :data:`DISTANCE_HEADER` floats of header, then the values
    of the rows it covers, indexed ``[row, y, x]``; see :func:`mesh_distance_kernel`): exact
    within the band, the band's value with the node's side beyond it, ``band`` off the rows."""
    head = wp.array(ptr=mesh, shape=(DISTANCE_HEADER,), dtype=float)
    h = head[3]
    k = int(wp.round((p[0] - head[0]) / h))
    j = int(wp.round((p[1] - head[1]) / h))
    i = int(wp.round((p[2] - head[2]) / h)) - int(head[5])
    nz = int(head[6])
    ny = int(head[7])
    nx = int(head[8])
    if i < 0 or i >= nz or j < 0 or j >= ny or k < 0 or k >= nx:
        return head[4]
    values = wp.array(ptr=mesh + wp.uint64(DISTANCE_HEADER * 4), shape=(nz, ny, nx), dtype=float)
    return values[i, j, k]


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


@wp.func
def triangle_closest(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3) -> wp.vec2:
    """Closest point of triangle ``abc`` to ``p`` as barycentric weights ``(u, v)`` of ``a``
    and ``b`` (``c``'s is ``1 - u - v``), by the triangle's Voronoi regions (vertices, then
    edges, then the face: Ericson, Real-Time Collision Detection, 5.1.5), in the order of
    operations of Warp's own point queries, so a distance from it is bitwise what
    ``wp.mesh_query_point_no_sign`` gives for the same triangle."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return wp.vec2(1.0, 0.0)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return wp.vec2(0.0, 1.0)
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return wp.vec2(1.0 - v, v)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return wp.vec2(0.0, 0.0)
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return wp.vec2(1.0 - w, 0.0)
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        v = 1.0 - w
        return wp.vec2(1.0 - v - w, v)
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return wp.vec2(1.0 - v - w, v)


@wp.func
def is_sliver(a: wp.vec3, b: wp.vec3, c: wp.vec3) -> bool:
    """Whether triangle ``abc`` is too thin to have a closest point (Warp's point queries skip
    such triangles too)."""
    e0 = b - a
    e1 = c - a
    e2 = c - b
    return wp.length(wp.cross(e0, e1)) / (wp.dot(e0, e0) + wp.dot(e1, e1) + wp.dot(e2, e2)) < 1.0e-6


@wp.func
def triangle_distance_sq(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3) -> float:
    """Squared distance [mm^2] from ``p`` to triangle ``abc`` (:func:`triangle_closest`)."""
    uv = triangle_closest(a, b, c, p)
    q = uv[0] * a + uv[1] * b + (1.0 - uv[0] - uv[1]) * c
    return wp.length_sq(q - p)


@wp.func
def face_plane(a: wp.vec3, b: wp.vec3, d: wp.vec3, c: wp.vec3, q: wp.vec3, dist: float) -> wp.vec4:
    """A half-space that triangle ``abd`` lies in, seen from a block's centre ``c`` (``q`` the
    triangle's closest point to it, ``dist`` [mm] their distance): ``(u, s)`` with ``u`` a
    direction of length under 1 (from ``q`` towards ``c``; the triangle's normal where ``c``
    is on it) and ``s`` [mm] the largest ``(v - c) . u`` of the corners ``v``, plus a margin
    for rounding. The triangle is the hull of its corners, so every point ``p`` is at least
    ``(p - c) . u - s`` from it: a node farther than that bound from its closest so far skips
    the triangle, and the bound holds for any ``u``, however rounded."""
    u = wp.cross(b - a, d - a)
    if dist > 1.0e-6 * (wp.length(c) + 1.0):
        u = c - q
    u = wp.normalize(u) * 0.99999
    s = wp.max(wp.dot(a - c, u), wp.max(wp.dot(b - c, u), wp.dot(d - c, u)))
    # the bound's and the compared distances' rounding: a few float32 steps of the
    # coordinates, far under this
    extent = wp.max(wp.length(a - c), wp.max(wp.length(b - c), wp.length(d - c)))
    return wp.vec4(u[0], u[1], u[2], s + 1.0e-5 * (extent + wp.length(c) + 1.0))


@wp.kernel
def block_faces_kernel(
    mesh: wp.uint64,
    triangles: wp.array2d(dtype=wp.vec3),
    origin: wp.vec3,
    spacing: wp.vec3,
    z0: int,
    zw: int,
    block: int,
    band: float,
    first: int,
    offsets: wp.array3d(dtype=int),
    fill: int,
    counts: wp.array3d(dtype=int),
    faces: wp.array(dtype=int),
    reaches: wp.array(dtype=float),
    planes: wp.array(dtype=wp.vec4),
):
    """The triangles that can hold the closest point of a node of a ``block^3`` block of grid
    nodes within ``band`` mm, one thread per block (run once to count, once to fill).

    With ``c`` the block's centre, ``R`` its half-diagonal and ``U = min(band, d(c) + R)`` (a
    bound on every node's distance that matters), a triangle is kept where it comes within
    ``U + R`` of ``c``: it holds the closest point of no node within the band otherwise. None
    are kept where the mesh is farther than ``band + R`` from ``c``. Parameters: ``mesh`` (Warp
    mesh id) and its ``triangles: array2d vec3 [mm]`` (the corners of each, ``(F, 3)``),
    ``origin, spacing: vec3 [mm]``, ``zw`` (the launch's first block row; ``z0`` unused),
    ``block``, ``band: float [mm]``, ``first`` (grid row of block row 0), ``offsets: array3d
    int`` (first face of each block in ``faces``, read when ``fill``), ``fill``; outputs
    ``counts: array3d int`` (faces per block) and, with ``fill``, ``faces: array int`` and
    ``reaches: array float [mm]`` (each face's distance from ``c``), in increasing distance, so
    a node can stop at the first face farther than its closest so far plus its offset from
    ``c``, and ``planes: array vec4`` (a half-space each face lies in, :func:`face_plane`), so
    a node can skip a face it is farther from than its closest so far.
    """
    t, bj, bk = wp.tid()
    bi = t + zw
    half = 0.5 * float(block - 1)
    c = wp.vec3(
        origin[0] + (float(bk * block) + half) * spacing[0],
        origin[1] + (float(bj * block) + half) * spacing[1],
        origin[2] + (float(first + bi * block) + half) * spacing[2],
    )
    if fill != 0 and counts[bi, bj, bk] == 0:
        return  # the count found none
    r = half * wp.sqrt(3.0) * spacing[0] * 1.001
    n = int(0)  # noqa: UP018 - a dynamic variable for Warp
    q = wp.mesh_query_point_no_sign(mesh, c, band + r)
    if q.result:
        dc = wp.length(c - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
        reach = (wp.min(band, dc + r) + r) * 1.0001 + 1.0e-4 * spacing[0]
        e = wp.vec3(reach, reach, reach)
        box = wp.mesh_query_aabb(mesh, c - e, c + e)
        face = int(0)  # noqa: UP018 - a dynamic variable for Warp
        while wp.mesh_query_aabb_next(box, face):
            a = triangles[face, 0]
            b = triangles[face, 1]
            d = triangles[face, 2]
            if not is_sliver(a, b, d):
                uv = triangle_closest(a, b, d, c)
                near = uv[0] * a + uv[1] * b + (1.0 - uv[0] - uv[1]) * d
                dist_sq = wp.length_sq(near - c)
                if dist_sq <= reach * reach:
                    if fill != 0:
                        # insertion into the block's list, kept sorted by distance
                        o = offsets[bi, bj, bk]
                        dist = wp.sqrt(dist_sq)
                        plane = face_plane(a, b, d, c, near, dist)
                        m = n
                        while m > 0 and reaches[o + m - 1] > dist:
                            faces[o + m] = faces[o + m - 1]
                            reaches[o + m] = reaches[o + m - 1]
                            planes[o + m] = planes[o + m - 1]
                            m -= 1
                        faces[o + m] = face
                        reaches[o + m] = dist
                        planes[o + m] = plane
                    n += 1
    counts[bi, bj, bk] = n


@wp.func
def block_closest(
    triangles: wp.array2d(dtype=wp.vec3),
    faces: wp.array(dtype=int),
    reaches: wp.array(dtype=float),
    planes: wp.array(dtype=wp.vec4),
    start: int,
    count: int,
    p: wp.vec3,
    centre: wp.vec3,
    band: float,
    h: float,
) -> float:
    """Distance [mm] from ``p`` to the closest of a block's faces (:func:`block_faces_kernel`:
    ``count`` from ``start``, sorted by their distance from the block's ``centre``), if under
    ``band``, else -1. Stops at the first face farther from the centre than the closest so far
    plus ``p``'s offset from it. Of triangles equally close (mirror images: their distances
    can still differ in the last bit once recomputed from the weights) the one with the lower
    index is taken, so the value does not depend on the block's list: tiled = untiled. The
    distance is bitwise ``wp.mesh_query_point_no_sign``'s closest point's for that triangle
    (same weights, ``wp.mesh_eval_position``'s sum)."""
    offset = wp.length(p - centre) * 1.0001 + 1.0e-4 * h
    best = band * band
    best_dist = band
    best_face = int(-1)  # noqa: UP018 - a dynamic variable for Warp
    best_v = float(0.0)  # noqa: UP018 - a dynamic variable for Warp
    best_w = float(0.0)  # noqa: UP018 - a dynamic variable for Warp
    for f in range(count):
        if reaches[start + f] - offset >= best_dist:
            break  # this face and the rest are farther than the closest so far
        plane = planes[start + f]
        o = p - centre
        if o[0] * plane[0] + o[1] * plane[1] + o[2] * plane[2] - plane[3] > best_dist:
            continue  # this face is farther than the closest so far (its half-space)
        face = faces[start + f]
        a = triangles[face, 0]
        b = triangles[face, 1]
        c = triangles[face, 2]
        uv = triangle_closest(a, b, c, p)
        w = 1.0 - uv[0] - uv[1]
        dist_sq = wp.length_sq(uv[0] * a + uv[1] * b + w * c - p)
        # a tie goes to the lower face index, whatever the list's order (a block's list
        # depends on where the block starts: a brick's rows start the blocks elsewhere)
        if dist_sq < best or (dist_sq == best and face < best_face):
            best = dist_sq
            best_dist = wp.sqrt(dist_sq)
            best_face = face
            best_v = uv[1]
            best_w = w
    if best_face < 0:
        return -1.0
    u = 1.0 - best_v - best_w  # the query's (u, v), then wp.mesh_eval_position
    a = triangles[best_face, 0]
    b = triangles[best_face, 1]
    c = triangles[best_face, 2]
    return wp.length(p - (a * u + b * best_v + c * (1.0 - u - best_v)))


@wp.kernel
def mesh_distance_kernel(
    mesh: wp.uint64,
    triangles: wp.array2d(dtype=wp.vec3),
    origin: wp.vec3,
    spacing: wp.vec3,
    z0: int,
    zw: int,
    band: float,
    offsets: wp.array2d(dtype=int),
    counts: wp.array2d(dtype=int),
    crossings: wp.array(dtype=float),
    block: int,
    block_offsets: wp.array3d(dtype=int),
    block_counts: wp.array3d(dtype=int),
    faces: wp.array(dtype=int),
    reaches: wp.array(dtype=float),
    planes: wp.array(dtype=wp.vec4),
    jitter_reach: float,
    values: wp.array3d(dtype=float),
):
    """A mesh domain's signed distance at every node of some grid rows, one thread per (z, y)
    row sweeping along x.

    The node's side comes from the parity of its row's crossings before it
    (:func:`row_crossings_kernel`), or, within ``jitter_reach`` of the mesh (where the row's ray
    passes too close to tell), from the angle-weighted pseudo-normal as :func:`mesh`. Within
    ``band`` mm of the mesh the distance is exact: the closest of its block's triangles
    (:func:`block_closest`), bitwise Warp's closest-point query; beyond, ``-band`` inside,
    ``band`` outside. Parameters as :func:`row_crossings_kernel` and :func:`block_faces_kernel`
    (``block_offsets``, ``block_counts``, ``faces``, ``reaches``), ``band: float [mm]``,
    ``jitter_reach: float [mm]``; output ``values: array3d float32 [mm]`` (``[row, y, x]``
    from the rows' first).
    """
    t, j = wp.tid()
    i = t + z0
    r = t + zw
    first = offsets[r, j]
    m = counts[r, j]
    before = int(0)  # noqa: UP018 - a dynamic variable for Warp
    bi = r // block
    bj = j // block
    half = 0.5 * float(block - 1)
    cy = origin[1] + (float(bj * block) + half) * spacing[1]
    cz = origin[2] + (float(i - r + bi * block) + half) * spacing[2]
    bk = int(-1)  # noqa: UP018 - a dynamic variable for Warp
    left = int(0)  # noqa: UP018 - nodes left in the block; a dynamic variable for Warp
    start = int(0)  # noqa: UP018 - a dynamic variable for Warp
    near = int(0)  # noqa: UP018 - a dynamic variable for Warp
    for k in range(values.shape[2]):
        if left == 0:  # the next block along the row
            bk += 1
            left = block
            start = block_offsets[bi, bj, bk]
            near = block_counts[bi, bj, bk]
        left -= 1
        p = node_position_mm(i, j, k, origin, spacing)
        while before < m:
            if crossings[first + before] >= p[0]:
                break
            before += 1
        side = float(1.0)  # noqa: UP018 - a dynamic variable for Warp
        if before % 2 == 1:
            side = -1.0
        d = side * band
        if near > 0:
            centre = wp.vec3(origin[0] + (float(bk * block) + half) * spacing[0], cy, cz)
            dist = block_closest(
                triangles, faces, reaches, planes, start, near, p, centre, band, spacing[0]
            )
            if dist >= 0.0:
                d = side * dist
                if dist < jitter_reach:  # the row's ray passes too close
                    s = wp.mesh_query_point_sign_normal(mesh, p, band, 1.0e-3)
                    d = s.sign * dist
        values[r, j, k] = d
