"""Kernels of the exact Euclidean distance transform, one separable pass per axis.

Volumes are indexed ``[z, y, x]``. The transform is the squared distance (mm^2) from each voxel
centre to the nearest feature voxel centre, computed in three passes over lines of the volume:

1. :data:`nearest_feature_z` -- along z, the 1-D distance to the nearest feature of the
   column (a forward and a backward sweep), written as ``hz^2 dz^2``;
2. :func:`envelope_pass_kernel` ``(1)`` then ``(2)`` -- along y, then x, the lower envelope of
   the parabolas ``g[k] + h^2 (i - k)^2`` over the line's previous values ``g`` (Felzenszwalb &
   Huttenlocher 2012, "Distance transforms of sampled functions", Theory Comput. 8:415),
   in place.

Arithmetic, chosen so that a voxel's value depends only on the candidates it is the minimum of
(not on the line's length, nor where the line starts): every candidate is evaluated as
``float64(g[k]) + h2 * float64((i - k)^2)`` from the integer offset ``i - k``, ``h2`` is a
float32-representable number (so ``h2 * (i - k)^2`` is exact in float64 for offsets below
2^14 and a fused multiply-add rounds like a multiply then an add), the minimum is taken over
these float64 values and rounded once to float32. Envelope tests use only differences of site
indices. Lines without any finite value stay ``+inf``.

Scratch: each thread owns one column ``t`` of ``sites`` and ``heights`` (``(n, threads)``, so
that neighbouring CUDA threads touch neighbouring addresses) for the envelope of its line.
Each kernel has a SciPy reference in ``tests/test_distance.py``.
"""

import functools

import warp as wp


@wp.func
def candidate(height: wp.float32, site: int, i: int, h2: wp.float64) -> wp.float64:
    """``height + h2 (i - site)^2`` in float64 (the product exact for ``|i - site| < 2^14``)."""
    d = wp.float64(i - site)
    return wp.float64(height) + h2 * (d * d)


@wp.kernel
def nearest_feature_z(
    features: wp.array3d(dtype=wp.uint8),
    h2: wp.float64,
    row0: int,
    line0: int,
    lines_per_thread: int,
    sq: wp.array3d(dtype=wp.float32),
):
    """Squared distance [mm^2] along z to the nearest voxel with ``features != 0`` in its column.

    ``features`` (Z, Y, X) uint8; ``h2`` = ``hz^2`` [mm^2], float32-representable; output
    ``sq`` (R, Y, X) float32 for the planes ``row0 .. row0 + R - 1`` of ``features``: ``h2 dz^2``
    or ``+inf`` in a column without a feature. The whole column is searched, so the planes
    around the output ones only cost a read. Thread ``t`` handles columns ``line0 + t *
    lines_per_thread + j`` (column ``r`` is ``(r // X, r % X)``), ``j < lines_per_thread``; the
    launch must cover only columns that exist.
    """
    t = wp.tid()
    nz = features.shape[0]
    nx = features.shape[2]
    rows = sq.shape[0]
    for j in range(lines_per_thread):
        r = line0 + t * lines_per_thread + j
        b = r // nx
        c = r % nx
        # Forward sweep: offset to the last feature at or before z (as a float; +inf if none).
        last = int(-1)  # noqa: UP018
        for z in range(row0 + rows):
            if features[z, b, c] != wp.uint8(0):
                last = z
            if z >= row0:
                if last >= 0:
                    sq[z - row0, b, c] = wp.float32(z - last)
                else:
                    sq[z - row0, b, c] = wp.inf
        # Backward sweep: the nearer of that and the first feature at or after z.
        nxt = int(-1)  # noqa: UP018
        for zr in range(nz - row0):
            z = nz - 1 - zr
            if features[z, b, c] != wp.uint8(0):
                nxt = z
            if z < row0 + rows:
                d = sq[z - row0, b, c]
                if nxt >= 0:
                    d = wp.min(d, wp.float32(nxt - z))
                if d < wp.inf:
                    sq[z - row0, b, c] = wp.float32(candidate(wp.float32(0.0), int(d), 0, h2))
                else:
                    sq[z - row0, b, c] = wp.inf


@functools.cache
def envelope_pass_kernel(axis: int):
    """Kernel of one envelope pass along ``axis`` (1 = y or 2 = x), in place on ``sq``.

    For each line ``g`` along ``axis`` it writes ``min_k (g[k] + h2 (i - k)^2)`` at each ``i``,
    over the sites ``k`` with a finite ``g[k]`` (``+inf`` where there is none): the exact
    lower envelope of parabolas, O(n) per line. Sites are pushed in increasing order; the top
    site ``b`` (below it ``a``) is dropped for a new site ``c`` only when its parabola is lowest
    nowhere (``y_bc < y_ab`` strictly, as a cross-multiplied comparison of offsets from ``b``,
    so a parabola that ties at one point stays). The envelope is then walked by comparing the
    candidates' values themselves, so the value written is the smaller of two neighbouring
    candidates evaluated by :func:`candidate`.

    Parameters: ``h2: float64`` (``h^2`` along ``axis`` [mm^2], float32-representable),
    ``line0: int``, ``lines_per_thread: int``; scratch ``sites: array2d int32`` and
    ``heights: array2d float32``, each ``(n, threads)``; in/out ``sq: array3d float32``.
    Line ``r`` is ``(r // B, r % B)`` over z and the other axis of the plane (``B`` its
    length); thread ``t`` handles lines ``line0 + t * lines_per_thread + j``,
    ``j < lines_per_thread``.
    """
    if axis not in (1, 2):
        raise ValueError(f"axis must be 1 or 2, got {axis}")

    @wp.func
    def get(sq: wp.array3d(dtype=wp.float32), a: int, b: int, i: int) -> wp.float32:
        if wp.static(axis == 1):
            return sq[a, i, b]
        return sq[a, b, i]

    @wp.func
    def put(sq: wp.array3d(dtype=wp.float32), a: int, b: int, i: int, v: wp.float32):
        if wp.static(axis == 1):
            sq[a, i, b] = v
        else:
            sq[a, b, i] = v

    @wp.kernel(module="unique")
    def envelope_pass(
        h2: wp.float64,
        line0: int,
        lines_per_thread: int,
        sites: wp.array2d(dtype=wp.int32),
        heights: wp.array2d(dtype=wp.float32),
        sq: wp.array3d(dtype=wp.float32),
    ):
        t = wp.tid()
        n = sq.shape[axis]
        nb = sq.shape[wp.static(3 - axis)]  # the plane's other axis
        for j in range(lines_per_thread):
            r = line0 + t * lines_per_thread + j
            a = r // nb
            b = r % nb
            # Lower envelope of the parabolas of the finite sites (a stack in the scratch).
            top = int(-1)  # noqa: UP018
            for c in range(n):
                gc = get(sq, a, b, c)
                if gc < wp.inf:
                    gcd = wp.float64(gc)
                    while top >= 1:
                        sb = int(sites[top, t])
                        sa = int(sites[top - 1, t])
                        gb = wp.float64(heights[top, t])
                        ga = wp.float64(heights[top - 1, t])
                        da = wp.float64(sb - sa)
                        dc = wp.float64(c - sb)
                        # y_bc < y_ab, both offsets from sb, times 2 h2 da dc > 0.
                        left = (gcd - gb + h2 * (dc * dc)) * da
                        right = (gb - ga - h2 * (da * da)) * dc
                        if left < right:
                            top -= 1
                        else:
                            break
                    top += 1
                    sites[top, t] = c
                    heights[top, t] = gc
            if top < 0:
                continue  # no finite value on the line: it stays +inf
            k = int(0)  # noqa: UP018
            for i in range(n):
                best = candidate(heights[k, t], int(sites[k, t]), i, h2)
                while k < top:
                    nxt = candidate(heights[k + 1, t], int(sites[k + 1, t]), i, h2)
                    if nxt <= best:
                        best = nxt
                        k += 1
                    else:
                        break
                put(sq, a, b, i, wp.float32(best))

    return envelope_pass
