"""Kernels of CT image analysis: moving-window counts and local-thickness sphere painting.

Volumes are indexed ``[z, y, x]``; voxel sizes are ``vec3(h_z, h_y, h_x)`` in mm. Masks are
``uint8`` (0 / 1) arrays. Each kernel has a NumPy / SciPy reference in
``tests/test_imaging_kernels.py``.
"""

import functools

import warp as wp

SHRINK = wp.constant(1.0 - 1.0e-5)
"""A sphere of radius ``r`` holds the voxels with ``|x - c|^2 < SHRINK r^2``: strictly closer than
the nearest other-phase voxel (at exactly ``r``), safe from rounding in ``r = sqrt(r^2)``."""


@functools.cache
def box_count_kernel(axis: int):
    """Kernel summing an ``int32`` volume over a window ``[i - h, i + h]`` along ``axis``.

    One thread per line along ``axis`` (launch dimension: the other two axes, in order); a
    running sum, so each voxel costs O(1) whatever the window. The window is clipped at the
    volume's edge (only voxels inside the volume count).

    Parameters: ``values: array3d int32``, ``half: int`` (voxels); output ``sums: array3d
    int32`` (same shape; must not alias ``values``).
    """
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis}")

    @wp.func
    def index(a: int, b: int, i: int) -> wp.vec3i:
        if wp.static(axis == 0):
            return wp.vec3i(i, a, b)
        elif wp.static(axis == 1):
            return wp.vec3i(a, i, b)
        return wp.vec3i(a, b, i)

    @wp.kernel(module="unique")
    def box_count(values: wp.array3d(dtype=wp.int32), half: int, sums: wp.array3d(dtype=wp.int32)):
        a, b = wp.tid()
        n = values.shape[axis]
        s = int(0)  # noqa: UP018
        for i in range(wp.min(half + 1, n)):
            p = index(a, b, i)
            s += values[p[0], p[1], p[2]]
        for i in range(n):
            p = index(a, b, i)
            sums[p[0], p[1], p[2]] = s
            j = i + half + 1
            if j < n:
                q = index(a, b, j)
                s += values[q[0], q[1], q[2]]
            j = i - half
            if j >= 0:
                q = index(a, b, j)
                s -= values[q[0], q[1], q[2]]

    return box_count


@functools.cache
def box_sweep_kernel(axis: int):
    """Kernel summing an ``int32`` volume over a window ``[i - h, i + h]`` along axis 0 or 1.

    The same sums as :func:`box_count_kernel`, as a recurrence between whole rows: one thread
    per index of the other outer axis sweeps ``axis`` and updates each x-row from the previous
    one (``sums[i] = sums[i - 1] + values[i + h] - values[i - h - 1]``), so memory is walked
    along x, contiguously (the line kernel strides through memory along z and y).

    Parameters: ``values: array3d int32``, ``half: int`` (voxels); output ``sums: array3d
    int32`` (same shape; must not alias ``values``). Launch dimension: the other outer axis.
    """
    if axis not in (0, 1):
        raise ValueError(f"axis must be 0 or 1, got {axis}")

    @wp.func
    def at(a: wp.array3d(dtype=wp.int32), t: int, i: int, k: int) -> int:
        if wp.static(axis == 0):
            return a[i, t, k]
        return a[t, i, k]

    @wp.func
    def put(a: wp.array3d(dtype=wp.int32), t: int, i: int, k: int, v: int):
        if wp.static(axis == 0):
            a[i, t, k] = v
        else:
            a[t, i, k] = v

    @wp.kernel(module="unique")
    def box_sweep(values: wp.array3d(dtype=wp.int32), half: int, sums: wp.array3d(dtype=wp.int32)):
        t = wp.tid()
        n = values.shape[axis]
        nx = values.shape[2]
        for k in range(nx):
            s = int(0)  # noqa: UP018
            for i in range(wp.min(half + 1, n)):
                s += at(values, t, i, k)
            put(sums, t, 0, k, s)
        for i in range(1, n):
            for k in range(nx):
                v = at(sums, t, i - 1, k)
                if i + half < n:
                    v += at(values, t, i + half, k)
                if i - half - 1 >= 0:
                    v -= at(values, t, i - half - 1, k)
                put(sums, t, i, k, v)

    return box_sweep


@wp.func
def clipped_width(i: int, half: int, n: int) -> int:
    """Voxels of the window ``[i - half, i + half]`` inside ``0 .. n - 1``."""
    return wp.min(i + half, n - 1) - wp.max(i - half, 0) + 1


@wp.kernel
def window_fraction_box(
    hits: wp.array3d(dtype=wp.int32),
    half: wp.vec3i,
    z0: int,
    fraction: wp.array3d(dtype=float),
):
    """``fraction = hits / (voxels of the clipped window)``, for a volume without an ROI.

    Launched over ``(planes, Y, X)`` from plane ``z0``, so z-slabs can run concurrently."""
    i, j, k = wp.tid()
    i = i + z0
    v = (
        clipped_width(i, half[0], hits.shape[0])
        * clipped_width(j, half[1], hits.shape[1])
        * clipped_width(k, half[2], hits.shape[2])
    )
    fraction[i, j, k] = float(hits[i, j, k]) / float(v)


@wp.kernel
def window_fraction(
    hits: wp.array3d(dtype=wp.int32),
    valid: wp.array3d(dtype=wp.int32),
    inside: wp.array3d(dtype=wp.uint8),
    fraction: wp.array3d(dtype=float),
):
    """``fraction = hits / valid`` where ``inside`` is set and ``valid > 0``; NaN elsewhere."""
    i, j, k = wp.tid()
    v = valid[i, j, k]
    if inside[i, j, k] == wp.uint8(0) or v == 0:
        fraction[i, j, k] = wp.nan
    else:
        fraction[i, j, k] = float(hits[i, j, k]) / float(v)


@wp.func
def last_below(keys: wp.array(dtype=float), value: float) -> int:
    """Largest ``j`` with ``keys[j] < value`` (``keys`` ascending, ``keys[0] < value``)."""
    lo = int(0)  # noqa: UP018
    hi = int(keys.shape[0] - 1)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if keys[mid] < value:
            lo = mid
        else:
            hi = mid - 1
    return lo


@wp.kernel
def distance_ridge(
    dist: wp.array3d(dtype=float),
    spacing: wp.vec3,
    ball_keys: wp.array(dtype=float),
    ball_reach: wp.array2d(dtype=float),
    hood: int,
    z_offset: int,
    ridge: wp.array3d(dtype=wp.uint8),
):
    """Flag the spheres not contained in a 26-neighbour's sphere (the distance ridge).

    Launched over ``(planes, Y, X)``: thread ``(i, j, k)`` tests voxel ``(i + z_offset, j, k)``,
    so disjoint z-slabs can run concurrently (one CPU thread each).

    ``dist`` is the Euclidean distance (mm) from each phase voxel to the nearest voxel centre of
    the other phase (0 outside the phase). The sphere of ``p`` is the voxel set
    ``{p + v : |v|^2 < dist[p]^2}``. It lies inside the sphere of the neighbour ``q = p + o``
    when ``dist[q]^2 > max_v |v - o|^2 = reach(dist[p], o) + |o|^2``; such a sphere changes no
    maximum and is dropped (``ridge = 0``). The test is on voxel sets (like Dougherty's
    ``DistanceRidge``), so the painted result equals painting every voxel's sphere.

    ``ball_keys`` (K,) ascending: the distinct ``|v|^2`` [mm^2] of lattice offsets;
    ``ball_reach[j, c]``: ``max (|v|^2 - 2 v . o_c)`` over offsets with ``|v|^2 <= keys[j]``, for
    the 7 offsets ``o_c = (a, b, c')`` in {0, 1}^3 scaled by ``spacing``, column
    ``4 a + 2 b + c' - 1`` (the ball is symmetric, so signs do not matter).
    """
    i, j, k = wp.tid()
    i = i + z_offset
    d = dist[i, j, k]
    ridge[i, j, k] = wp.uint8(0)
    if d <= 0.0:
        return
    nz = dist.shape[0]
    ny = dist.shape[1]
    nx = dist.shape[2]
    row = last_below(ball_keys, d * d * SHRINK)
    w = hood + 1
    # the 26 nearest neighbours first (most spheres lie in one of them), then the rest
    for ring in range(2):
        lim = wp.where(ring == 0, wp.min(hood, 1), hood)
        inner = wp.where(ring == 0, 0, 1)
        for di in range(-lim, lim + 1):
            for dj in range(-lim, lim + 1):
                for dk in range(-lim, lim + 1):
                    a = i + di
                    b = j + dj
                    c = k + dk
                    near = wp.max(wp.max(wp.abs(di), wp.abs(dj)), wp.abs(dk)) <= inner
                    inside = a >= 0 and a < nz and b >= 0 and b < ny and c >= 0 and c < nx
                    if inside and not near and (di != 0 or dj != 0 or dk != 0):
                        dq = dist[a, b, c]
                        if dq >= d:
                            oz = float(di) * spacing[0]
                            oy = float(dj) * spacing[1]
                            ox = float(dk) * spacing[2]
                            col = (wp.abs(di) * w + wp.abs(dj)) * w + wp.abs(dk) - 1
                            need = ball_reach[row, col] + oz * oz + oy * oy + ox * ox
                            if dq * dq * SHRINK > need * (1.0 + 1.0e-6):
                                return
    ridge[i, j, k] = wp.uint8(1)


@wp.kernel
def paint_spheres(
    centres: wp.array(dtype=wp.vec3i),
    radii: wp.array(dtype=float),
    spacing: wp.vec3,
    radius_map: wp.array3d(dtype=float),
):
    """Write into every voxel the largest radius of the given spheres that contain it.

    One thread per sphere; voxel ``x`` is inside the sphere at ``c`` of radius ``r`` (mm) when
    ``|x - c| < r`` (strictly: the sphere touches the other phase's nearest voxel centre). Rows
    are walked only over their x-span inside the sphere, so a sphere costs its own volume.
    ``radius_map`` must start at 0; the result is independent of the order of the spheres.
    """
    t = wp.tid()
    c = centres[t]
    r = radii[t]
    r2 = r * r * SHRINK
    nz = radius_map.shape[0]
    ny = radius_map.shape[1]
    nx = radius_map.shape[2]
    mz = int(wp.floor(r / spacing[0]))
    my = int(wp.floor(r / spacing[1]))
    for di in range(-mz, mz + 1):
        a = c[0] + di
        if a >= 0 and a < nz:
            rz = float(di) * spacing[0]
            for dj in range(-my, my + 1):
                b = c[1] + dj
                ry = float(dj) * spacing[1]
                rem = r2 - rz * rz - ry * ry
                if b >= 0 and b < ny and rem > 0.0:
                    mx = int(wp.floor(wp.sqrt(rem) / spacing[2]))
                    if float(mx) * spacing[2] * float(mx) * spacing[2] >= rem:
                        mx = mx - 1
                    k0 = wp.max(c[2] - mx, 0)
                    k1 = wp.min(c[2] + mx, nx - 1)
                    for k in range(k0, k1 + 1):
                        if radius_map[a, b, k] < r:
                            wp.atomic_max(radius_map, a, b, k, r)


PAINT_BLOCK = wp.constant(4)
"""Edge (voxels) of the blocks of the sorted painter: a block's 4^3 voxels are one ``uint64``
mask, bit ``(lz * 4 + ly) * 4 + lx`` for the voxel at ``(lz, ly, lx)`` in the block."""


@wp.func
def next_block(links: wp.array3d(dtype=wp.int32), bz: int, by: int, bx: int) -> int:
    """First block ``>= bx`` of block row ``(bz, by)`` with voxels left to paint
    (path-halving union-find over the row's finished blocks)."""
    r = bx
    while links[bz, by, r] != r:
        up = links[bz, by, links[bz, by, r]]
        links[bz, by, r] = up
        r = up
    return r


@wp.func
def block_row_span(c: wp.vec3i, bz: int, by: int, r2: float, spacing: wp.vec3, nx: int) -> wp.vec2i:
    """The blocks ``(bx0, bx1)`` of block row ``(bz, by)`` that the sphere at ``c``
    (``|x - c|^2 < r2``, mm^2) reaches; ``bx1 < bx0`` when it reaches none."""
    gz = wp.max(wp.max(bz * PAINT_BLOCK - c[0], c[0] - (bz * PAINT_BLOCK + 3)), 0)
    gy = wp.max(wp.max(by * PAINT_BLOCK - c[1], c[1] - (by * PAINT_BLOCK + 3)), 0)
    hz = float(gz) * spacing[0]
    hy = float(gy) * spacing[1]
    rem = r2 - hz * hz - hy * hy  # from the row's nearest plane and line
    if rem <= 0.0:
        return wp.vec2i(0, -1)
    mx = int(wp.floor(wp.sqrt(rem) / spacing[2]))  # |k - c_x| h_x < sqrt(rem)
    if float(mx) * spacing[2] * float(mx) * spacing[2] >= rem:
        mx = mx - 1
    return wp.vec2i(wp.max(c[2] - mx, 0) // PAINT_BLOCK, wp.min(c[2] + mx, nx - 1) // PAINT_BLOCK)


@wp.func
def row_reach(rem: float, h: float) -> int:
    """A sphere row's half-width in voxels: ``floor(sqrt(rem) / h)``, less one where that
    voxel is not strictly inside (float32, as :func:`paint_spheres` computes it); -1 when
    ``rem <= 0``."""
    if rem <= 0.0:
        return -1
    m = int(wp.floor(wp.sqrt(rem) / h))
    if float(m) * h * float(m) * h >= rem:
        m = m - 1
    return m


@wp.func
def paint_block(
    m: wp.uint64,
    bz: int,
    by: int,
    bx: int,
    c: wp.vec3i,
    r2: float,
    radius: float,
    spacing: wp.vec3,
    radius_map: wp.array3d(dtype=float),
) -> wp.uint64:
    """Paint ``radius`` on the voxels of block ``(bz, by, bx)`` whose bit is set in ``m`` and
    that lie in the sphere at ``c`` (``|x - c|^2 < r2``, mm^2); returns their bits.

    Layers and rows of the block with no bit set cost a shift; in a row with bits the
    sphere's x-range is one mask (:func:`row_reach`), so only painted voxels are touched.
    Bits of voxels beyond the volume's edge are never set, so no index leaves the volume.
    """
    one = wp.uint64(1)
    none = wp.uint64(0)
    nib = wp.uint64(15)
    z0 = bz * PAINT_BLOCK
    y0 = by * PAINT_BLOCK
    x0 = bx * PAINT_BLOCK
    done = none
    for lz in range(PAINT_BLOCK):
        layer = (m >> wp.uint64(lz * 16)) & wp.uint64(0xFFFF)
        rz = float(z0 + lz - c[0]) * spacing[0]
        rem_z = r2 - rz * rz
        if layer != none and rem_z > 0.0:
            for ly in range(PAINT_BLOCK):
                row = (layer >> wp.uint64(ly * 4)) & nib
                if row != none:
                    ry = float(y0 + ly - c[1]) * spacing[1]
                    half = row_reach(rem_z - ry * ry, spacing[2])
                    lo = wp.max(c[2] - half - x0, 0)
                    hi = wp.min(c[2] + half - x0, 3)
                    if half >= 0 and lo <= hi:
                        span = ((one << wp.uint64(hi + 1)) - one) & ~((one << wp.uint64(lo)) - one)
                        hits = row & span
                        if hits != none:
                            for lx in range(lo, hi + 1):
                                if (hits >> wp.uint64(lx)) & one != none:
                                    radius_map[z0 + lz, y0 + ly, x0 + lx] = radius
                            done = done | (hits << wp.uint64((lz * 4 + ly) * 4))
    return done


@wp.kernel
def paint_spheres_sorted(
    centres: wp.array(dtype=wp.vec3i),
    radii: wp.array(dtype=float),
    spacing: wp.vec3,
    z_lo: int,
    z_hi: int,
    free: wp.array3d(dtype=wp.uint64),
    links: wp.array3d(dtype=wp.int32),
    radius_map: wp.array3d(dtype=float),
):
    """Sequential sphere painting, largest sphere first (launch with ``dim=1``).

    Same result as :func:`paint_spheres`: spheres come sorted by decreasing radius, so a voxel
    takes the radius of the first sphere that reaches it and is never visited again. Two
    structures skip finished work:

    * ``free[bz, by, bx]`` (``uint64``) holds one bit per voxel of the ``4^3`` block still to
      paint (see :data:`PAINT_BLOCK`); bits of voxels outside the phase or the volume are 0. A
      row of a block with no bit left costs a shift; a voxel is tested only while its bit is set.
    * ``links`` (``[Z_blocks, Y_blocks, X_blocks + 1]``; ``links[bz, by, bx] = bx`` while the
      block has bits left, ``bx + 1`` once it is empty) jumps over finished blocks of a block
      row, so a sphere walks only the blocks it can still paint.

    Only planes ``z_lo .. z_hi`` are painted: slabs whose bounds are multiples of 4 touch
    disjoint words and can run concurrently (one CPU thread each). For the CPU, where a kernel
    runs one thread; on a GPU :func:`paint_spheres` paints every sphere in parallel instead.
    """
    ny = radius_map.shape[1]
    nx = radius_map.shape[2]
    none = wp.uint64(0)
    for t in range(centres.shape[0]):
        c = centres[t]
        r = radii[t]
        r2 = r * r * SHRINK
        mz = int(wp.floor(r / spacing[0]))
        my = int(wp.floor(r / spacing[1]))
        z0 = wp.max(c[0] - mz, z_lo)
        z1 = wp.min(c[0] + mz, z_hi)
        y0 = wp.max(c[1] - my, 0)
        y1 = wp.min(c[1] + my, ny - 1)
        for bz in range(z0 // PAINT_BLOCK, z1 // PAINT_BLOCK + 1):
            for by in range(y0 // PAINT_BLOCK, y1 // PAINT_BLOCK + 1):
                span = block_row_span(c, bz, by, r2, spacing, nx)
                if span[1] >= span[0]:
                    bx_end = span[1]
                    bx = next_block(links, bz, by, span[0])
                    while bx <= bx_end:
                        m = free[bz, by, bx]
                        m = m & ~paint_block(m, bz, by, bx, c, r2, r, spacing, radius_map)
                        free[bz, by, bx] = m
                        if m == none:
                            links[bz, by, bx] = bx + 1
                        bx = next_block(links, bz, by, bx + 1)


@wp.kernel
def pack_blocks(
    mask: wp.array3d(dtype=wp.uint8), z_offset: int, free: wp.array3d(dtype=wp.uint64)
):
    """One ``uint64`` per ``4^3`` block of ``mask``: bit ``(lz * 4 + ly) * 4 + lx`` set where the
    voxel is 1 (see :data:`PAINT_BLOCK`); voxels beyond the volume's edge give 0 bits.

    Launched over block planes ``(planes, Y_blocks, X_blocks)`` from plane ``z_offset``, so
    disjoint runs of planes can run concurrently (one CPU thread each).
    """
    bz, by, bx = wp.tid()
    bz = bz + z_offset
    nz = mask.shape[0]
    ny = mask.shape[1]
    nx = mask.shape[2]
    m = wp.uint64(0)
    for lz in range(PAINT_BLOCK):
        a = bz * PAINT_BLOCK + lz
        for ly in range(PAINT_BLOCK):
            b = by * PAINT_BLOCK + ly
            for lx in range(PAINT_BLOCK):
                k = bx * PAINT_BLOCK + lx
                if a < nz and b < ny and k < nx:
                    if mask[a, b, k] != wp.uint8(0):
                        bit = (lz * PAINT_BLOCK + ly) * PAINT_BLOCK + lx
                        m = m | (wp.uint64(1) << wp.uint64(bit))
    free[bz, by, bx] = m


@wp.kernel
def paint_spheres_level(
    centres: wp.array(dtype=wp.vec3i),
    radius: float,
    spacing: wp.vec3,
    free: wp.array3d(dtype=wp.uint64),
    radius_map: wp.array3d(dtype=float),
):
    """Paint spheres that all have the same ``radius`` (mm) (the GPU painter).

    Launched once per distinct radius, largest first, over ``(spheres, block planes)``: thread
    ``(t, i)`` paints the ``i``-th plane of 4^3 blocks that sphere ``t`` spans in z. A voxel
    whose bit in ``free`` (the block masks of :func:`paint_spheres_sorted`) is set has no
    radius yet, and every sphere of this launch would give it the same one, so threads write
    ``radius`` without ordering and clear the bits they painted with an atomic ``and``. Blocks
    with no bit left cost one look. The result equals :func:`paint_spheres` on the voxels whose
    bits were set.
    """
    t, i = wp.tid()
    c = centres[t]
    r2 = radius * radius * SHRINK
    nz = radius_map.shape[0]
    ny = radius_map.shape[1]
    nx = radius_map.shape[2]
    none = wp.uint64(0)
    mz = int(wp.floor(radius / spacing[0]))
    my = int(wp.floor(radius / spacing[1]))
    bz = wp.max(c[0] - mz, 0) // PAINT_BLOCK + i
    if bz * PAINT_BLOCK > wp.min(c[0] + mz, nz - 1):
        return
    y0 = wp.max(c[1] - my, 0)
    y1 = wp.min(c[1] + my, ny - 1)
    for by in range(y0 // PAINT_BLOCK, y1 // PAINT_BLOCK + 1):
        span = block_row_span(c, bz, by, r2, spacing, nx)
        if span[1] >= span[0]:
            bx0 = span[0]
            bx1 = span[1]
            for bx in range(bx0, bx1 + 1):
                m = free[bz, by, bx]
                if m != none:
                    done = paint_block(m, bz, by, bx, c, r2, radius, spacing, radius_map)
                    if done != none:
                        wp.atomic_and(free, bz, by, bx, ~done)


@wp.kernel
def glcm_pairs_kernel(
    q: wp.array3d(dtype=wp.int32),
    offsets: wp.array2d(dtype=int),
    n: int,
    n_src: int,
    per_slice: int,
    counts: wp.array(dtype=wp.int64),
):
    """Ordered grey-level pair counts: ``counts[s, m, q[p], q[p + o_m]] += 1`` for every source
    voxel ``p`` in a slice below ``n_src`` whose partner ``p + o_m`` lies in the volume.

    One thread per source row ``(z, y)``, launched over ``(n_src, Y)``. ``offsets`` (M, 3)
    ``(dz, dy, dx)`` with ``dz >= 0``; ``counts`` is the flat C-order view of ``(S, M, n, n)``
    where ``s`` is the source slice if ``per_slice`` (``S = n_src``), else 0 (``S = 1``). Grey
    levels in ``0 .. n - 1`` (an extra level for voxels outside a mask is the caller's to drop).
    CPU only: the counts are plain increments, right where a launch runs on one thread, as a
    Warp CPU launch does.
    """
    i, j = wp.tid()
    nz = q.shape[0]
    ny = q.shape[1]
    nx = q.shape[2]
    s = wp.where(per_slice != 0, i, 0)
    for m in range(offsets.shape[0]):
        a = i + offsets[m, 0]
        b = j + offsets[m, 1]
        dx = offsets[m, 2]
        base = (s * offsets.shape[0] + m) * n * n
        if a < nz and b >= 0 and b < ny:
            for k in range(wp.max(0, -dx), wp.min(nx, nx - dx)):
                c = base + q[i, j, k] * n + q[a, b, k + dx]
                counts[c] = counts[c] + wp.int64(1)
