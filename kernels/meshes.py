"""Kernels on triangle meshes: self-intersection test of a domain mesh."""

import warp as wp


@wp.kernel
def count_self_intersections(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    indices: wp.array2d(dtype=int),
    count: wp.array(dtype=int),
):
    """Count pairs of triangles that cross (each pair once; triangles sharing a corner skipped).

    One thread per triangle: its bounding box is queried in the mesh's BVH and every candidate
    with a larger index is tested with ``intersect_tri_tri``.
    """
    t = wp.tid()
    a = indices[t, 0]
    b = indices[t, 1]
    c = indices[t, 2]
    p0 = points[a]
    p1 = points[b]
    p2 = points[c]
    lo = wp.min(wp.min(p0, p1), p2)
    hi = wp.max(wp.max(p0, p1), p2)
    query = wp.mesh_query_aabb(mesh, lo, hi)
    other = int(0)  # noqa: UP018 -- Warp needs int() for a variable the query writes
    while wp.mesh_query_aabb_next(query, other):
        if other > t:
            d = indices[other, 0]
            e = indices[other, 1]
            f = indices[other, 2]
            shared = (
                d == a
                or d == b
                or d == c
                or e == a
                or e == b
                or e == c
                or f == a
                or f == b
                or f == c
            )
            if not shared:
                if wp.intersect_tri_tri(p0, p1, p2, points[d], points[e], points[f]) != 0:
                    wp.atomic_add(count, 0, 1)


@wp.kernel
def index_to_mm(
    index: wp.array(dtype=wp.vec3),
    origin: wp.vec3,
    h: float,
    z0: float,
    points: wp.array(dtype=wp.vec3),
):
    """Marching-cubes vertices in index units (x, y, z; z from row ``z0``) to mm."""
    v = index[wp.tid()]
    points[wp.tid()] = wp.vec3(
        origin[0] + v[0] * h, origin[1] + v[1] * h, origin[2] + (v[2] + z0) * h
    )


@wp.kernel
def face_volume_sums(
    points: wp.array(dtype=wp.vec3),
    indices: wp.array(dtype=int),
    sums: wp.array(dtype=wp.float64),
    degenerate: wp.array(dtype=int),
):
    """Six times the signed volume of a triangle soup, spread over ``len(sums)`` slots (fewer
    atomic collisions), and a count of triangles with two coincident corners."""
    t = wp.tid()
    a = points[indices[3 * t]]
    b = points[indices[3 * t + 1]]
    c = points[indices[3 * t + 2]]
    wp.atomic_add(sums, t % sums.shape[0], wp.float64(wp.dot(a, wp.cross(b, c))))
    if a == b or b == c or c == a:
        wp.atomic_add(degenerate, 0, 1)


@wp.kernel
def flip_faces(indices: wp.array(dtype=int)):
    """Reverse every triangle's winding in place."""
    t = wp.tid()
    k = indices[3 * t + 1]
    indices[3 * t + 1] = indices[3 * t + 2]
    indices[3 * t + 2] = k


@wp.kernel
def swap_xz(index: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    """(a, b, c) -> (c, b, a): Warp's marching cubes reads a [z, y, x] array as (x, y, z)."""
    v = index[wp.tid()]
    out[wp.tid()] = wp.vec3(v[2], v[1], v[0])


@wp.kernel
def translate_points(
    points: wp.array(dtype=wp.vec3), offset: wp.vec3, out: wp.array(dtype=wp.vec3)
):
    """``out = points + offset`` [mm]."""
    out[wp.tid()] = points[wp.tid()] + offset


@wp.kernel
def stl_rows(
    points: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    rows: wp.array2d(dtype=float),
):
    """Binary-STL row of face ``t``: unit normal (zero for a zero-area triangle), then the
    three corners [mm]."""
    t = wp.tid()
    a = points[faces[t, 0]]
    b = points[faces[t, 1]]
    c = points[faces[t, 2]]
    n = wp.cross(b - a, c - a)
    length = wp.length(n)
    if length > 0.0:
        n = n / length
    for i in range(3):
        rows[t, i] = n[i]
        rows[t, 3 + i] = a[i]
        rows[t, 6 + i] = b[i]
        rows[t, 9 + i] = c[i]


@wp.func
def _stored_edge(faces: wp.array2d(dtype=wp.int32), t: int, s: int, low: int) -> wp.vec2i:
    """Side ``s`` of face ``t`` as (the vertex that stores it, the one it leads to): the
    directed edge ``a -> b`` at ``a`` (``low`` 0), or the undirected ``{a, b}`` at the lower
    of the two (``low`` 1)."""
    a = faces[t, s]
    b = faces[t, (s + 1) % 3]
    if low != 0:
        return wp.vec2i(wp.min(a, b), wp.max(a, b))
    return wp.vec2i(a, b)


@wp.kernel
def out_degrees(
    faces: wp.array2d(dtype=wp.int32),
    low: int,
    degree: wp.array(dtype=int),
    used: wp.array(dtype=wp.uint8),
):
    """Edges each vertex stores (:func:`_stored_edge`, one per side of each face), and the
    vertices the faces use. One thread per face."""
    t = wp.tid()
    for s in range(3):
        wp.atomic_add(degree, _stored_edge(faces, t, s, low)[0], 1)
        used[faces[t, s]] = wp.uint8(1)


@wp.kernel
def out_neighbours(
    faces: wp.array2d(dtype=wp.int32),
    low: int,
    offsets: wp.array(dtype=int),
    fill: wp.array(dtype=int),
    targets: wp.array(dtype=int),
):
    """Each stored edge (:func:`_stored_edge`) ``a -> b`` as ``b`` in ``a``'s slice of
    ``targets`` (from ``offsets[a]``; ``fill`` counts the slots taken). One thread per face."""
    t = wp.tid()
    for s in range(3):
        e = _stored_edge(faces, t, s, low)
        slot = wp.atomic_add(fill, e[0], 1)
        targets[offsets[e[0]] + slot] = e[1]


@wp.func
def _occurrences(targets: wp.array(dtype=int), lo: int, hi: int, v: int) -> int:
    n = int(0)  # noqa: UP018
    for m in range(lo, hi):
        if targets[m] == v:
            n += 1
    return n


@wp.kernel
def edge_pairing(
    offsets: wp.array(dtype=int),
    targets: wp.array(dtype=int),
    z0: int,
    zw: int,
    counts: wp.array(dtype=int),
):
    """Per vertex ``a = zw + t`` (``z0`` unused: slab launch parameters): adds to ``counts``
    [directed edges ``a -> b`` that are repeated or whose reverse ``b -> a`` does not occur
    exactly once, undirected edges ``{a, b}`` first seen at ``a``]. A mesh is closed and
    consistently wound exactly when the first count is 0."""
    a = zw + wp.tid()
    lo = offsets[a]
    hi = offsets[a + 1]
    bad = int(0)  # noqa: UP018
    edges = int(0)  # noqa: UP018
    for m in range(lo, hi):
        b = targets[m]
        same = _occurrences(targets, lo, hi, b)
        back = _occurrences(targets, offsets[b], offsets[b + 1], a)
        if same != 1 or back != 1:
            bad += 1
        first = True  # no earlier a -> b (that one counts the edge)
        if same != 1:
            first = _occurrences(targets, lo, m, b) == 0
        if first and (a < b or back == 0):
            edges += 1
    wp.atomic_add(counts, 0, bad)
    wp.atomic_add(counts, 1, edges)


@wp.kernel
def edge_uses(
    offsets: wp.array(dtype=int),
    targets: wp.array(dtype=int),
    z0: int,
    zw: int,
    open_edge: wp.array(dtype=wp.uint8),
    counts: wp.array(dtype=int),
):
    """Per vertex ``a = zw + t`` (``z0`` unused: slab launch parameters) of undirected edge
    lists (each use of an edge ``{a, b}``, ``a <= b``, stored as ``b`` at ``a``): adds to
    ``counts`` [distinct edges, edges more than two faces use] and sets ``open_edge`` at the
    first slot of each edge one face uses (``open_edge`` starts 0)."""
    a = zw + wp.tid()
    lo = offsets[a]
    hi = offsets[a + 1]
    edges = int(0)  # noqa: UP018
    over = int(0)  # noqa: UP018
    for m in range(lo, hi):
        b = targets[m]
        if _occurrences(targets, lo, m, b) == 0:
            edges += 1
            uses = _occurrences(targets, m, hi, b)
            if uses == 1:
                open_edge[m] = wp.uint8(1)
            if uses > 2:
                over += 1
    wp.atomic_add(counts, 0, edges)
    wp.atomic_add(counts, 1, over)
