"""Connected components on the device: lock-free union-find (hook roots by compare-and-swap,
path halving), on grid nodes of one phase (6-connectivity) and on a triangle mesh's edges; and
the watertightness / measure passes of a mesh check.

After :func:`unite` (one kernel) and :data:`flatten_kernel` (the next), every element's parent
is its component's root, which is the smallest index in the component (a root is only ever
hooked under a smaller one).
"""

import warp as wp


@wp.func
def find_root(parent: wp.array(dtype=int), x: int) -> int:
    """Root of ``x``, halving the path on the way (a benign race: an ancestor stays one)."""
    while True:
        p = parent[x]
        if p == x:
            return x
        g = parent[p]
        if g != p:
            parent[x] = g
        x = g


@wp.func
def unite(parent: wp.array(dtype=int), a: int, b: int):
    """Join the components of ``a`` and ``b``: the larger root is hooked under the smaller."""
    while True:
        ra = find_root(parent, a)
        rb = find_root(parent, b)
        if ra == rb:
            return
        lo = wp.min(ra, rb)
        hi = wp.max(ra, rb)
        if wp.atomic_cas(parent, hi, hi, lo) == hi:
            return


@wp.kernel
def iota_kernel(parent: wp.array(dtype=int)):
    parent[wp.tid()] = wp.tid()


@wp.kernel
def flatten_kernel(parent: wp.array(dtype=int)):
    """Every element's parent set to its root. The walk only reads: a halving write here could
    land after another thread's root write and leave a non-root ancestor behind (on a GPU)."""
    i = wp.tid()
    r = parent[i]
    while parent[r] != r:
        r = parent[r]
    parent[i] = r


@wp.func
def in_phase(f: float, solid: int) -> int:
    if (f <= 0.0) == (solid != 0):
        return 1
    return 0


@wp.kernel
def unite_grid_kernel(f: wp.array3d(dtype=float), solid: int, parent: wp.array(dtype=int)):
    """Nodes of one phase (``solid`` 1: ``f <= 0``; 0: ``f > 0``) joined to their +x, +y, +z
    neighbours of the same phase."""
    i, j, k = wp.tid()
    nz, ny, nx = f.shape[0], f.shape[1], f.shape[2]
    if in_phase(f[i, j, k], solid) == 0:
        return
    n = (i * ny + j) * nx + k
    if k + 1 < nx:
        if in_phase(f[i, j, k + 1], solid) != 0:
            unite(parent, n, n + 1)
    if j + 1 < ny:
        if in_phase(f[i, j + 1, k], solid) != 0:
            unite(parent, n, n + nx)
    if i + 1 < nz:
        if in_phase(f[i + 1, j, k], solid) != 0:
            unite(parent, n, n + nx * ny)


@wp.kernel
def component_sizes_kernel(
    f: wp.array3d(dtype=float),
    solid: int,
    parent: wp.array(dtype=int),
    size: wp.array(dtype=int),
    totals: wp.array(dtype=int),
):
    """Per phase node: its root's size += 1; ``totals`` = [nodes of the phase, components]."""
    i, j, k = wp.tid()
    ny, nx = f.shape[1], f.shape[2]
    if in_phase(f[i, j, k], solid) == 0:
        return
    n = (i * ny + j) * nx + k
    r = parent[n]
    wp.atomic_add(size, r, 1)
    wp.atomic_add(totals, 0, 1)
    if r == n:
        wp.atomic_add(totals, 1, 1)


@wp.kernel
def count_roots_grid_kernel(
    f: wp.array3d(dtype=float), solid: int, parent: wp.array(dtype=int), count: wp.array(dtype=int)
):
    """``count[0]`` += the components of one phase (its nodes that are their own root)."""
    i, j, k = wp.tid()
    ny, nx = f.shape[1], f.shape[2]
    n = (i * ny + j) * nx + k
    if in_phase(f[i, j, k], solid) != 0 and parent[n] == n:
        wp.atomic_add(count, 0, 1)


@wp.kernel
def max_size_kernel(size: wp.array(dtype=int), best: wp.array(dtype=int)):
    """``best[0]`` = the largest component size (``best`` starts at [0, big])."""
    wp.atomic_max(best, 0, size[wp.tid()])


@wp.kernel
def largest_root_kernel(size: wp.array(dtype=int), best: wp.array(dtype=int)):
    """``best[1]`` = the smallest root of a component of the largest size."""
    n = wp.tid()
    if size[n] == best[0]:
        wp.atomic_min(best, 1, n)


@wp.kernel
def clear_loose_kernel(
    f: wp.array3d(dtype=float), parent: wp.array(dtype=int), main: int, keep: int
):
    """Solid nodes outside component ``main`` made void (``max(|f|, 1e-6)``) unless ``keep``."""
    i, j, k = wp.tid()
    ny, nx = f.shape[1], f.shape[2]
    v = f[i, j, k]
    if v <= 0.0 and keep == 0:
        if parent[(i * ny + j) * nx + k] != main:
            f[i, j, k] = wp.max(wp.abs(v), 1.0e-6)


@wp.kernel
def mark_border_kernel(
    f: wp.array3d(dtype=float), parent: wp.array(dtype=int), outside: wp.array(dtype=wp.uint8)
):
    """Void nodes on the grid's border mark their component as reaching the outside."""
    i, j, k = wp.tid()
    nz, ny, nx = f.shape[0], f.shape[1], f.shape[2]
    if f[i, j, k] <= 0.0:
        return
    if i == 0 or j == 0 or k == 0 or i == nz - 1 or j == ny - 1 or k == nx - 1:
        outside[parent[(i * ny + j) * nx + k]] = wp.uint8(1)


@wp.kernel
def fill_cavities_kernel(
    f: wp.array3d(dtype=float),
    parent: wp.array(dtype=int),
    outside: wp.array(dtype=wp.uint8),
    keep: int,
    counts: wp.array(dtype=int),
):
    """Void nodes of components not reaching the outside made solid unless ``keep``;
    ``counts`` = [enclosed nodes, enclosed components]."""
    i, j, k = wp.tid()
    ny, nx = f.shape[1], f.shape[2]
    v = f[i, j, k]
    if v <= 0.0:
        return
    n = (i * ny + j) * nx + k
    r = parent[n]
    if outside[r] != wp.uint8(0):
        return
    wp.atomic_add(counts, 0, 1)
    if r == n:
        wp.atomic_add(counts, 1, 1)
    if keep == 0:
        f[i, j, k] = -wp.max(wp.abs(v), 1.0e-6)


# ----------------------------------------------------------------------------- mesh checks


@wp.kernel
def edge_keys_kernel(
    faces: wp.array2d(dtype=wp.int32),
    nv: wp.int64,
    forward: wp.array(dtype=wp.int64),
    backward: wp.array(dtype=wp.int64),
    used: wp.array(dtype=wp.uint8),
):
    """Directed edge ``(a, b)`` of corner ``s`` of face ``t`` as ``a nv + b`` and reversed."""
    t, s = wp.tid()
    a = wp.int64(faces[t, s])
    b = wp.int64(faces[t, (s + 1) % 3])
    forward[3 * t + s] = a * nv + b
    backward[3 * t + s] = b * nv + a
    used[faces[t, s]] = wp.uint8(1)


@wp.kernel
def compare_sorted_kernel(
    forward: wp.array(dtype=wp.int64), backward: wp.array(dtype=wp.int64), bad: wp.array(dtype=int)
):
    """``bad`` = [positions where the sorted lists differ, repeated directed edges]."""
    i = wp.tid()
    if forward[i] != backward[i]:
        wp.atomic_add(bad, 0, 1)
    if i > 0:
        if forward[i] == forward[i - 1]:
            wp.atomic_add(bad, 1, 1)


@wp.kernel
def undirected_keys_kernel(
    faces: wp.array2d(dtype=wp.int32), nv: wp.int64, keys: wp.array(dtype=wp.int64)
):
    t, s = wp.tid()
    a = wp.int64(faces[t, s])
    b = wp.int64(faces[t, (s + 1) % 3])
    keys[3 * t + s] = wp.min(a, b) * nv + wp.max(a, b)


@wp.kernel
def count_unique_kernel(keys: wp.array(dtype=wp.int64), count: wp.array(dtype=int)):
    i = wp.tid()
    if i == 0 or keys[i] != keys[i - 1]:
        wp.atomic_add(count, 0, 1)


@wp.kernel
def unite_faces_kernel(faces: wp.array2d(dtype=wp.int32), parent: wp.array(dtype=int)):
    t = wp.tid()
    unite(parent, faces[t, 0], faces[t, 1])
    unite(parent, faces[t, 1], faces[t, 2])


@wp.kernel
def unite_edges_kernel(edges: wp.array2d(dtype=int), parent: wp.array(dtype=int)):
    """The two ends of each edge ``(E, 2)`` of a graph joined."""
    e = wp.tid()
    unite(parent, edges[e, 0], edges[e, 1])


@wp.kernel
def count_roots_kernel(
    parent: wp.array(dtype=int), used: wp.array(dtype=wp.uint8), counts: wp.array(dtype=int)
):
    """``counts`` = [used vertices, components among them]."""
    v = wp.tid()
    if used[v] != wp.uint8(0):
        wp.atomic_add(counts, 0, 1)
        if parent[v] == v:
            wp.atomic_add(counts, 1, 1)


@wp.kernel
def measures_kernel(
    points: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    sums: wp.array2d(dtype=wp.float64),
):
    """Twice the area and six times the signed volume, spread over ``sums.shape[0]`` slots
    (fewer atomic collisions). Each triangle in float64 from its float32 corners, so the CPU
    and CUDA agree to rounding of the sums (float32 products differed by ~1e-5 on an H100)."""
    t = wp.tid()
    a = wp.vec3d(points[faces[t, 0]])
    b = wp.vec3d(points[faces[t, 1]])
    c = wp.vec3d(points[faces[t, 2]])
    slot = t % sums.shape[0]
    wp.atomic_add(sums, slot, 0, wp.length(wp.cross(b - a, c - a)))
    wp.atomic_add(sums, slot, 1, wp.dot(a, wp.cross(b, c)))
