"""Fused marching cubes: one counting kernel, per-slab prefix sums, one emitting kernel.

The case table is *built* here, not copied: for each of the 256 sign patterns of a cube's
corners, every face's crossing edges are joined into segments (on a face with four crossings,
the segments cut off the solid corners, so the two cells sharing the face always agree: no
cracks), the segments are chained into closed loops on the cube's surface, and each loop is
fanned into triangles. Segments are directed with the solid corner on their right seen from
outside the cube, which winds every triangle counter-clockwise seen from the void side: the
normals point up the field, out of the solid (solid is ``f <= 0``).

Vertices: one per crossing grid edge, owned by the edge's lower node (edges along +x, +y, +z),
at ``t = f0 / (f0 - f1)`` clamped to ``[T_MIN, 1 - T_MIN]`` so no two vertices of a cell
coincide and no triangle has zero area (three points strictly inside distinct cube edges are
never collinear). Each triangle's corners are looked up from the owning nodes' prefix sums.

Arrays are indexed [z, y, x]; corner ``c`` of a cell is at offset ``(c & 1, c >> 1 & 1, c >> 2)``
in (x, y, z).
"""

from __future__ import annotations

import warp as wp

T_MIN = 1.0 / 1024.0
"""Smallest edge fraction of a vertex from either end node (grid-edge units)."""


def _corner(c: int) -> tuple[int, int, int]:
    return (c & 1, (c >> 1) & 1, (c >> 2) & 1)


def _edges() -> list[tuple[int, int]]:
    """The 12 cube edges as (lower corner, upper corner), sorted."""
    out = []
    for a in range(8):
        for axis in range(3):
            if not (a >> axis) & 1:
                out.append((a, a | (1 << axis)))
    return sorted(out)


EDGES = _edges()


def _edge_node(e: int) -> tuple[int, int, int, int]:
    """Edge ``e`` as (dx, dy, dz, axis): the owning node's offset from the cell origin."""
    a, b = EDGES[e]
    return (*_corner(a), (a ^ b).bit_length() - 1)


def _faces() -> list[tuple[tuple[float, float, float], list[int]]]:
    """The 6 cube faces as (outward normal, 4 corners counter-clockwise seen from outside)."""
    faces = []
    for f in range(3):
        u, v = 1 << ((f + 1) % 3), 1 << ((f + 2) % 3)
        for side in (0, 1):
            base = side << f
            ring = [base, base | u, base | u | v, base | v]
            if side == 0:
                ring.reverse()
            normal = tuple(float(2 * side - 1) if i == f else 0.0 for i in range(3))
            faces.append((normal, ring))
    return faces


def _mid(e: int) -> tuple[float, ...]:
    a, b = EDGES[e]
    return tuple(0.5 * (p + q) for p, q in zip(_corner(a), _corner(b), strict=True))


def _left_of(normal, p, q, c) -> float:
    """> 0 when corner ``c`` lies left of segment p->q seen from outside along ``normal``."""
    d = [q[i] - p[i] for i in range(3)]
    r = [c[i] - p[i] for i in range(3)]
    cross = (d[1] * r[2] - d[2] * r[1], d[2] * r[0] - d[0] * r[2], d[0] * r[1] - d[1] * r[0])
    return sum(normal[i] * cross[i] for i in range(3))


def _segments(case: int) -> dict[int, int]:
    """Directed surface segments on the cube's faces, as start edge -> end edge."""
    void = lambda c: (case >> c) & 1  # noqa: E731
    edge_of = {frozenset(ab): i for i, ab in enumerate(EDGES)}
    nxt: dict[int, int] = {}
    for normal, ring in _faces():
        sides = [(ring[i], ring[(i + 1) % 4]) for i in range(4)]
        cut = [edge_of[frozenset(s)] for s in sides if void(s[0]) != void(s[1])]
        if len(cut) == 2:
            pairs = [(cut[0], cut[1], ring[0])]
        elif len(cut) == 4:  # ambiguous face: cut off each solid corner
            pairs = []
            for i, c in enumerate(ring):
                if not void(c):
                    before = edge_of[frozenset(sides[i - 1])]
                    after = edge_of[frozenset(sides[i])]
                    pairs.append((before, after, c))
        else:
            pairs = []
        for p, q, ref in pairs:
            left = _left_of(normal, _mid(p), _mid(q), _corner(ref)) > 0
            if left == (not void(ref)):  # the solid side must be on the right
                p, q = q, p
            assert p not in nxt
            nxt[p] = q
    return nxt


def _case_triangles(case: int) -> list[tuple[int, int, int]]:
    nxt = _segments(case)
    assert sorted(nxt) == sorted(nxt.values()), f"case {case}: open loop"
    tris, seen = [], set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop = [start]
        while nxt[loop[-1]] != start:
            loop.append(nxt[loop[-1]])
        seen.update(loop)
        tris += [(loop[0], loop[i], loop[i + 1]) for i in range(1, len(loop) - 1)]
    return tris


def build_tables() -> tuple[list[int], list[int]]:
    """(start index of each case's triangles, 257 entries; flat edge ids, 3 per triangle)."""
    start, edges = [0], []
    for case in range(256):
        for tri in _case_triangles(case):
            edges += tri
        start.append(len(edges) // 3)
    return start, edges


TRI_START, TRI_EDGES = build_tables()
MAX_TRIANGLES = max(b - a for a, b in zip(TRI_START, TRI_START[1:], strict=False))
EDGE_NODE = [_edge_node(e) for e in range(12)]


@wp.struct
class CaseTables:
    """The case table on a device, for the emitting kernels: ``tri_start`` (257,) each case's
    first triangle (:data:`TRI_START`), ``tri_edges`` (3 T,) its triangles' corner edges
    (:data:`TRI_EDGES`), ``edge_node`` (12, 4) each edge's owning node's offset (dx, dy, dz)
    and axis (:data:`EDGE_NODE`)."""

    tri_start: wp.array(dtype=int)
    tri_edges: wp.array(dtype=int)
    edge_node: wp.array2d(dtype=int)


@wp.func
def _crossed(a: float, b: float) -> int:
    if (a > 0.0) != (b > 0.0):
        return 1
    return 0


@wp.func
def _case(f: wp.array3d(dtype=float), i: int, j: int, k: int) -> int:
    code = int(0)  # noqa: UP018
    for c in range(8):
        if f[i + (c >> 2), j + ((c >> 1) & 1), k + (c & 1)] > 0.0:
            code = code | (1 << c)
    return code


@wp.func
def _bits_count(b: int) -> int:
    return (b & 1) + ((b >> 1) & 1) + ((b >> 2) & 1)


@wp.kernel
def count_kernel(
    f: wp.array3d(dtype=float),
    tri_start: wp.array(dtype=int),
    codes: wp.array3d(dtype=wp.uint8),
    vcount: wp.array(dtype=int),
    tcount: wp.array(dtype=int),
):
    """Per node: which of its +x, +y, +z edges cross zero (bits 0-2), its cell's triangle count
    (bits 3-5), and both counts as int32 for the prefix sums."""
    i, j, k = wp.tid()
    nz, ny, nx = f.shape[0], f.shape[1], f.shape[2]
    f0 = f[i, j, k]
    b = int(0)  # noqa: UP018
    if k + 1 < nx:
        b = b | _crossed(f0, f[i, j, k + 1])
    if j + 1 < ny:
        b = b | (_crossed(f0, f[i, j + 1, k]) << 1)
    if i + 1 < nz:
        b = b | (_crossed(f0, f[i + 1, j, k]) << 2)
    t = int(0)  # noqa: UP018
    if k + 1 < nx and j + 1 < ny and i + 1 < nz:
        code = _case(f, i, j, k)
        t = tri_start[code + 1] - tri_start[code]
    n = (i * ny + j) * nx + k
    codes[i, j, k] = wp.uint8(b | (t << 3))
    vcount[n] = _bits_count(b)
    tcount[n] = t


@wp.func
def _vertex_id(
    codes: wp.array3d(dtype=wp.uint8),
    voff: wp.array(dtype=int),
    vbase: wp.array(dtype=int),
    slab_rows: int,
    i: int,
    j: int,
    k: int,
    axis: int,
) -> int:
    ny, nx = codes.shape[1], codes.shape[2]
    b = int(codes[i, j, k]) & 7
    rank = _bits_count(b & ((1 << axis) - 1))
    return voff[(i * ny + j) * nx + k] + vbase[i // slab_rows] + rank


@wp.func
def _to_mm(origin: wp.vec3d, h: wp.float64, x: float, y: float, z: float) -> wp.vec3:
    """Index units to mm, in float64 then rounded once: bitwise
    :func:`scaffold.meshing.marching_cubes.index_to_mm` and a brick seam's plane height."""
    return wp.vec3(
        wp.float32(origin[0] + wp.float64(x) * h),
        wp.float32(origin[1] + wp.float64(y) * h),
        wp.float32(origin[2] + wp.float64(z) * h),
    )


@wp.func
def _fraction(a: float, b: float) -> float:
    return wp.clamp(a / (a - b), T_MIN, 1.0 - T_MIN)


@wp.func
def _node_vertices(
    f: wp.array3d(dtype=float),
    i: int,
    j: int,
    k: int,
    b: int,
    origin: wp.vec3d,
    h: wp.float64,
    y: float,
    z: float,
    out: int,
    points: wp.array(dtype=wp.vec3),
):
    """The vertices of node [i, j, k]'s crossing edges ``b`` (bits 0-2: +x, +y, +z), in mm,
    into ``points[out]`` on; ``y`` and ``z`` are the node's grid indices (z from the grid's
    first row), as floats."""
    f0 = f[i, j, k]
    x = float(k)
    n = int(out)
    if b & 1:
        points[n] = _to_mm(origin, h, x + _fraction(f0, f[i, j, k + 1]), y, z)
        n += 1
    if b & 2:
        points[n] = _to_mm(origin, h, x, y + _fraction(f0, f[i, j + 1, k]), z)
        n += 1
    if b & 4:
        points[n] = _to_mm(origin, h, x, y, z + _fraction(f0, f[i + 1, j, k]))


@wp.kernel
def emit_kernel(
    f: wp.array3d(dtype=float),
    codes: wp.array3d(dtype=wp.uint8),
    voff: wp.array(dtype=int),
    toff: wp.array(dtype=int),
    vbase: wp.array(dtype=int),
    tbase: wp.array(dtype=int),
    slab_rows: int,
    tables: CaseTables,
    origin: wp.vec3d,
    h: wp.float64,
    z0: int,
    points: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
):
    """Per node: its crossing edges' vertices (in mm, grid row ``z0`` + i) and its cell's
    triangles, at the offsets the prefix sums gave."""
    i, j, k = wp.tid()
    ny, nx = f.shape[1], f.shape[2]
    c = int(codes[i, j, k])
    b = c & 7
    n = (i * ny + j) * nx + k
    slab = i // slab_rows
    if b != 0:
        _node_vertices(
            f, i, j, k, b, origin, h, float(j), float(i + z0), voff[n] + vbase[slab], points
        )
    nt = c >> 3
    if nt > 0:
        out = toff[n] + tbase[slab]
        first = tables.tri_start[_case(f, i, j, k)]
        for q in range(nt):
            for s in range(3):
                e = tables.tri_edges[3 * (first + q) + s]
                faces[out + q, s] = _vertex_id(
                    codes,
                    voff,
                    vbase,
                    slab_rows,
                    i + tables.edge_node[e, 2],
                    j + tables.edge_node[e, 1],
                    k + tables.edge_node[e, 0],
                    tables.edge_node[e, 3],
                )


# ------------------------------------------------------------------ row-wise kernels (CPU)
# One thread per (z, y) row of nodes, sweeping x: a node's vertices and a cell's triangles are
# numbered by a running count along the row from the row's first id (an exclusive prefix sum
# over rows), so scratch is one byte per node and two ints per row instead of four ints per
# node. The numbering is the per-node kernels' exactly: nodes in [z, y, x] order, then the
# edge axis; cells in the same order, then the case's triangles.


@wp.func
def _void(v: float, bit: int) -> int:
    return wp.where(v > 0.0, bit, 0)


@wp.func
def _column_signs(f: wp.array3d(dtype=float), i: int, i1: int, j: int, j1: int, k: int) -> int:
    """Void bits of nodes (i, j, k), (i, j1, k), (i1, j, k), (i1, j1, k) at bits 0, 2, 4, 6: a
    cell's corners with ``c & 1 == 0`` when ``i1 = i + 1`` and ``j1 = j + 1`` (at the grid's
    edge ``i1 = i`` or ``j1 = j``: the row itself, so that edge shows no crossing)."""
    return (
        _void(f[i, j, k], 1)
        | _void(f[i, j1, k], 4)
        | _void(f[i1, j, k], 16)
        | _void(f[i1, j1, k], 64)
    )


@wp.kernel
def count_rows_kernel(
    f: wp.array3d(dtype=float),
    tri_start: wp.array(dtype=int),
    z0: int,
    row0: int,
    codes: wp.array3d(dtype=wp.uint8),
    vrow: wp.array2d(dtype=int),
    trow: wp.array2d(dtype=int),
):
    """Per row ``(row0 + t, j)``: each node's code as :func:`count_kernel` writes it (crossing
    edges in bits 0-2, its cell's triangle count in bits 3-5) and the row's vertex and
    triangle totals. ``z0`` is unused (the parameters of a launch over z slabs).

    Each node's sign is read once per row that needs it, without branches: the sweep keeps the
    void bits of the four rows a cell spans at columns k and k + 1, and the edges' crossings
    are their differences."""
    t, j = wp.tid()
    i = t + row0
    nz, ny, nx = f.shape[0], f.shape[1], f.shape[2]
    i1 = wp.min(i + 1, nz - 1)
    j1 = wp.min(j + 1, ny - 1)
    cells = wp.where(i1 > i and j1 > j, 1, 0)
    nv = int(0)  # noqa: UP018
    nt = int(0)  # noqa: UP018
    low = _column_signs(f, i, i1, j, j1, 0)
    for k in range(nx):
        k1 = wp.min(k + 1, nx - 1)  # the last column: itself, no x crossing and no cell
        high = _column_signs(f, i, i1, j, j1, k1)
        b = ((low ^ high) & 1) | ((((low >> 2) ^ low) & 1) << 1) | ((((low >> 4) ^ low) & 1) << 2)
        code = low | (high << 1)
        n = (tri_start[code + 1] - tri_start[code]) * cells * wp.where(k1 > k, 1, 0)
        codes[i, j, k] = wp.uint8(b | (n << 3))
        nv += _bits_count(b)
        nt += n
        low = high
    vrow[i, j] = nv
    trow[i, j] = nt


@wp.func
def _advance(codes: wp.array3d(dtype=wp.uint8), i: int, j: int, pos: int, count: int, k: int):
    """(k, count + vertices of nodes ``pos .. k - 1`` of row (i, j)): a lazy running count."""
    c = int(count)
    for m in range(pos, k):
        c += _bits_count(int(codes[i, j, m]) & 7)
    return k, c


@wp.kernel
def emit_rows_kernel(
    f: wp.array3d(dtype=float),
    codes: wp.array3d(dtype=wp.uint8),
    vbase: wp.array2d(dtype=int),
    tbase: wp.array2d(dtype=int),
    tables: CaseTables,
    origin: wp.vec3d,
    h: wp.float64,
    z0: int,
    row0: int,
    points: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
):
    """Per row ``(row0 + t, j)``: its nodes' vertices (mm, at grid row ``z0 + t``) and its
    cells' triangles, at the row's first ids ``vbase`` / ``tbase`` plus running counts;
    bitwise :func:`emit_kernel`'s output.

    Nodes with code 0 (no crossing edge, no triangle: most of them) cost one byte read. The
    four rows a cell touches (this one, y + 1, z + 1, both: slots ``2 dz + dy``) each keep a
    running vertex count, the other three advanced lazily to the cell's column when it has
    triangles; a triangle corner on node (i + dz, j + dy, k + dx) is its row's first id + the
    count before column k + dx + the rank of its edge's axis among the node's crossings."""
    t, j = wp.tid()
    i = t + row0
    nz, ny, nx = f.shape[0], f.shape[1], f.shape[2]
    i1 = wp.min(i + 1, nz - 1)
    j1 = wp.min(j + 1, ny - 1)
    cells = i1 > i and j1 > j
    base00 = vbase[i, j]
    base01 = vbase[i, j1]
    base10 = vbase[i1, j]
    base11 = vbase[i1, j1]
    n00 = int(0)  # noqa: UP018 -- vertices of this row before column k
    pos01 = int(0)  # noqa: UP018 -- the other rows' lazy counts: column, vertices before it
    n01 = int(0)  # noqa: UP018
    pos10 = int(0)  # noqa: UP018
    n10 = int(0)  # noqa: UP018
    pos11 = int(0)  # noqa: UP018
    n11 = int(0)  # noqa: UP018
    tri = int(tbase[i, j])
    y = float(j)
    z = float(t + z0)
    for k in range(nx):
        c = int(codes[i, j, k])
        if c != 0:
            b = c & 7
            if b != 0:
                _node_vertices(f, i, j, k, b, origin, h, y, z, base00 + n00, points)
            nt = c >> 3
            if cells and nt > 0:
                pos01, n01 = _advance(codes, i, j1, pos01, n01, k)
                pos10, n10 = _advance(codes, i1, j, pos10, n10, k)
                pos11, n11 = _advance(codes, i1, j1, pos11, n11, k)
                # crossing bits of the cell's x-low and x-high nodes in the four rows
                lo01 = int(codes[i, j1, k]) & 7
                lo10 = int(codes[i1, j, k]) & 7
                lo11 = int(codes[i1, j1, k]) & 7
                start = tables.tri_start[_case(f, i, j, k)]
                for q in range(nt):
                    for s in range(3):
                        e = tables.tri_edges[3 * (start + q) + s]
                        dx = tables.edge_node[e, 0]
                        slot = 2 * tables.edge_node[e, 2] + tables.edge_node[e, 1]
                        first = base00 + n00
                        node = b
                        if slot == 1:
                            first = base01 + n01
                            node = lo01
                        elif slot == 2:
                            first = base10 + n10
                            node = lo10
                        elif slot == 3:
                            first = base11 + n11
                            node = lo11
                        if dx != 0:  # the next column: past this node's vertices
                            first += _bits_count(node)
                            if slot == 0:
                                node = int(codes[i, j, k + 1]) & 7
                            elif slot == 1:
                                node = int(codes[i, j1, k + 1]) & 7
                            elif slot == 2:
                                node = int(codes[i1, j, k + 1]) & 7
                            else:
                                node = int(codes[i1, j1, k + 1]) & 7
                        rank = _bits_count(node & ((1 << tables.edge_node[e, 3]) - 1))
                        faces[tri + q, s] = first + rank
                tri += nt
            n00 += _bits_count(b)
