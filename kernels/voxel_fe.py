"""Matrix-free linear elasticity on a voxel grid: y = K x without a stored matrix, and multigrid.

Every solid voxel is a trilinear hexahedron with one shared element stiffness ``ke`` (24 x 24,
stored as 8 x 8 blocks of 3 x 3), scaled per voxel by ``scale`` (0 in void). Nodes are the voxel
corners, ``(nz + 1, ny + 1, nx + 1)`` of them, flattened as ``(k * (ny + 1) + j) * (nx + 1) + i``;
a vector is one ``vec3d`` per node. Corner ``b`` of a voxel is at offset
``(b & 1, (b >> 1) & 1, (b >> 2) & 1)`` along ``(x, y, z)``.

Each node gathers from the (up to) 8 voxels around it, so no two threads write the same value
(no atomics; the same result on every device and every split). A node's degrees of freedom are
*free* where the bit ``1 << c`` of its ``free`` mask is set (component ``c`` = x, y, z); fixed
and inactive ones (touching no solid voxel) are 0. Kernels parameterised by a z range take
``z0, zw``: the first node row of the launch and, unused here, the row offset of a split.
"""

import warp as wp


@wp.func
def node_index(k: int, j: int, i: int, ny: int, nx: int):
    """Flat index of node ``[k, j, i]`` of a grid of ``(ny + 1) x (nx + 1)`` nodes per row."""
    return (k * (ny + 1) + j) * (nx + 1) + i


@wp.func
def free_vec(bits: wp.uint8):
    """1.0 where a component's free bit is set, else 0.0."""
    m = int(bits)
    return wp.vec3d(wp.float64(m & 1), wp.float64((m >> 1) & 1), wp.float64((m >> 2) & 1))


@wp.func
def gather_stiffness(
    u: wp.array[wp.vec3d],
    scale: wp.array3d[wp.float64],
    ke: wp.array2d[wp.mat33d],
    stencil: wp.array[wp.mat33d],
    k: int,
    j: int,
    i: int,
    nz: int,
    ny: int,
    nx: int,
):
    """Row ``[k, j, i]`` of ``K u``: the sum over the solid voxels around the node.

    A node inside a uniform region (all 8 voxels present with one scale) uses the 27-point
    ``stencil`` (the 8 voxels' blocks summed per neighbour, 27 products instead of 64).
    """
    acc = wp.vec3d()
    uniform = int(0)  # noqa: UP018 (a Warp int the branch may reassign)
    s0 = wp.float64(0.0)
    if i > 0 and i < nx and j > 0 and j < ny and k > 0 and k < nz:
        s0 = scale[k - 1, j - 1, i - 1]
        if s0 != wp.float64(0.0):
            uniform = 1
            for e in range(1, 8):
                if scale[k - 1 + ((e >> 2) & 1), j - 1 + ((e >> 1) & 1), i - 1 + (e & 1)] != s0:
                    uniform = 0
    if uniform == 1:
        row = (nx + 1) * (ny + 1)
        n = node_index(k, j, i, ny, nx)
        for m in range(27):
            d = (m // 9 - 1) * row + ((m // 3) % 3 - 1) * (nx + 1) + (m % 3 - 1)
            acc += stencil[m] * u[n + d]
        return s0 * acc
    for e in range(8):
        ex = i - 1 + (e & 1)
        ey = j - 1 + ((e >> 1) & 1)
        ez = k - 1 + ((e >> 2) & 1)
        if ex >= 0 and ex < nx and ey >= 0 and ey < ny and ez >= 0 and ez < nz:
            s = scale[ez, ey, ex]
            if s != wp.float64(0.0):
                a = 7 - e  # this node's corner in the voxel
                part = wp.vec3d()
                for b in range(8):
                    m = node_index(ez + ((b >> 2) & 1), ey + ((b >> 1) & 1), ex + (b & 1), ny, nx)
                    part += ke[a, b] * u[m]
                acc += s * part
    return acc


@wp.kernel
def stiffness_apply_kernel(
    u: wp.array[wp.vec3d],
    scale: wp.array3d[wp.float64],
    ke: wp.array2d[wp.mat33d],
    stencil: wp.array[wp.mat33d],
    free: wp.array[wp.uint8],
    masked: int,
    z0: int,
    zw: int,
    y: wp.array[wp.vec3d],
):
    """``y = K u`` on nodes rows ``z0 + tid``; with ``masked`` only free components (others 0).

    Inactive nodes (``free == 0`` and not touching a solid voxel) get 0 either way.
    """
    kk, j, i = wp.tid()
    k = kk + z0
    nz = scale.shape[0]
    ny = scale.shape[1]
    nx = scale.shape[2]
    n = node_index(k, j, i, ny, nx)
    bits = free[n]
    if masked != 0 and bits == wp.uint8(0):
        y[n] = wp.vec3d()
        return
    acc = gather_stiffness(u, scale, ke, stencil, k, j, i, nz, ny, nx)
    if masked != 0:
        acc = wp.cw_mul(acc, free_vec(bits))
    y[n] = acc


@wp.kernel
def block_diagonal_inverse_kernel(
    scale: wp.array3d[wp.float64],
    ke: wp.array2d[wp.mat33d],
    free: wp.array[wp.uint8],
    dinv: wp.array[wp.mat33d],
):
    """Inverse of each node's 3 x 3 diagonal block of K restricted to its free components.

    A fixed component's row and column are replaced by the identity before the inversion, then
    zeroed, so ``dinv @ r`` is 0 there.
    """
    k, j, i = wp.tid()
    nz = scale.shape[0]
    ny = scale.shape[1]
    nx = scale.shape[2]
    n = node_index(k, j, i, ny, nx)
    bits = free[n]
    if bits == wp.uint8(0):
        dinv[n] = wp.mat33d()
        return
    d = wp.mat33d()
    for e in range(8):
        ex = i - 1 + (e & 1)
        ey = j - 1 + ((e >> 1) & 1)
        ez = k - 1 + ((e >> 2) & 1)
        if ex >= 0 and ex < nx and ey >= 0 and ey < ny and ez >= 0 and ez < nz:
            s = scale[ez, ey, ex]
            if s != wp.float64(0.0):
                d += s * ke[7 - e, 7 - e]
    f = free_vec(bits)
    mask = wp.outer(f, f)
    one = wp.identity(n=3, dtype=wp.float64)
    d = wp.cw_mul(d, mask) + one - wp.diag(f)
    dinv[n] = wp.cw_mul(wp.inverse(d), mask)


@wp.kernel
def active_nodes_kernel(scale: wp.array3d[wp.float64], active: wp.array[wp.uint8]):
    """1 for nodes that touch a voxel of nonzero ``scale``, else 0."""
    k, j, i = wp.tid()
    nz = scale.shape[0]
    ny = scale.shape[1]
    nx = scale.shape[2]
    hit = int(0)  # noqa: UP018 (a Warp int the loop may reassign)
    for e in range(8):
        ex = i - 1 + (e & 1)
        ey = j - 1 + ((e >> 1) & 1)
        ez = k - 1 + ((e >> 2) & 1)
        if ex >= 0 and ex < nx and ey >= 0 and ey < ny and ez >= 0 and ez < nz:
            if scale[ez, ey, ex] != wp.float64(0.0):
                hit = 1
    active[node_index(k, j, i, ny, nx)] = wp.uint8(hit)


# ---------------------------------------------------------------- vector algebra


@wp.kernel
def dot_partial_kernel(
    a: wp.array[wp.vec3d], b: wp.array[wp.vec3d], count: int, out: wp.array[wp.float64]
):
    """``out[t] = sum over n = t, t + T, ... of a[n] . b[n]`` (T threads): a dot in parts."""
    t = wp.tid()
    stride = out.shape[0]
    s = wp.float64(0.0)
    n = t
    while n < count:
        s += wp.dot(a[n], b[n])
        n += stride
    out[t] = s


@wp.kernel
def cg_step_kernel(
    p: wp.array[wp.vec3d], q: wp.array[wp.vec3d], alpha: wp.float64,
    x: wp.array[wp.vec3d], r: wp.array[wp.vec3d],
):  # fmt: skip
    """``x += alpha p``, ``r -= alpha q``."""
    n = wp.tid()
    x[n] = x[n] + alpha * p[n]
    r[n] = r[n] - alpha * q[n]


@wp.kernel
def xpby_kernel(z: wp.array[wp.vec3d], beta: wp.float64, p: wp.array[wp.vec3d]):
    """``p = z + beta p``."""
    n = wp.tid()
    p[n] = z[n] + beta * p[n]


@wp.kernel
def axpby_kernel(
    alpha: wp.float64, a: wp.array[wp.vec3d], beta: wp.float64, b: wp.array[wp.vec3d],
    out: wp.array[wp.vec3d],
):  # fmt: skip
    """``out = alpha a + beta b`` (``out`` may be ``b``)."""
    n = wp.tid()
    out[n] = alpha * a[n] + beta * b[n]


@wp.kernel
def block_jacobi_kernel(dinv: wp.array[wp.mat33d], r: wp.array[wp.vec3d], z: wp.array[wp.vec3d]):
    """``z = D^-1 r`` node by node."""
    n = wp.tid()
    z[n] = dinv[n] * r[n]


@wp.kernel
def chebyshev_step_kernel(
    dinv: wp.array[wp.mat33d], r: wp.array[wp.vec3d], a: wp.float64, b: wp.float64,
    d: wp.array[wp.vec3d], x: wp.array[wp.vec3d],
):  # fmt: skip
    """One Chebyshev smoothing step: ``d = a d + b D^-1 r``, ``x += d``."""
    n = wp.tid()
    dn = a * d[n] + b * (dinv[n] * r[n])
    d[n] = dn
    x[n] = x[n] + dn


# ---------------------------------------------------------------- grid transfer


@wp.func
def coarse_weight(f: int, c: int):
    """Weight of coarse node ``c`` in the trilinear value at fine node ``f`` (one axis)."""
    d = f - 2 * c
    w = wp.float64(0.0)
    if d == 0:
        w = wp.float64(1.0)
    elif d == 1 or d == -1:
        w = wp.float64(0.5)
    return w


@wp.kernel
def prolong_add_kernel(
    coarse: wp.array[wp.vec3d],
    free: wp.array[wp.uint8],
    cny: int,
    cnx: int,
    ny: int,
    nx: int,
    fine: wp.array[wp.vec3d],
):
    """``fine += P coarse`` at free components; fine node ``f`` sits at coarse ``f / 2``.

    ``ny, nx`` and ``cny, cnx`` are the fine and coarse voxel counts.
    """
    k, j, i = wp.tid()
    n = node_index(k, j, i, ny, nx)
    bits = free[n]
    if bits == wp.uint8(0):
        return
    acc = wp.vec3d()
    for c in range(8):
        ci = i // 2 + (c & 1) * (i & 1)
        cj = j // 2 + ((c >> 1) & 1) * (j & 1)
        ck = k // 2 + ((c >> 2) & 1) * (k & 1)
        # each odd axis splits between two coarse nodes; an even one has one (counted once)
        if ((c & 1) == 0 or (i & 1) == 1) and (((c >> 1) & 1) == 0 or (j & 1) == 1):
            if ((c >> 2) & 1) == 0 or (k & 1) == 1:
                w = coarse_weight(i, ci) * coarse_weight(j, cj) * coarse_weight(k, ck)
                acc += w * coarse[node_index(ck, cj, ci, cny, cnx)]
    fine[n] = fine[n] + wp.cw_mul(acc, free_vec(bits))


@wp.kernel
def restrict_kernel(
    fine: wp.array[wp.vec3d],
    cfree: wp.array[wp.uint8],
    nz: int,
    ny: int,
    nx: int,
    cny: int,
    cnx: int,
    coarse: wp.array[wp.vec3d],
):
    """``coarse = P^T fine`` at the coarse free components (the transpose of the prolongation).

    ``nz, ny, nx`` are the fine voxel counts (fine nodes ``0 .. n`` per axis).
    """
    ck, cj, ci = wp.tid()
    cn = node_index(ck, cj, ci, cny, cnx)
    bits = cfree[cn]
    if bits == wp.uint8(0):
        coarse[cn] = wp.vec3d()
        return
    acc = wp.vec3d()
    for dk in range(-1, 2):
        k = 2 * ck + dk
        if k >= 0 and k <= nz:
            for dj in range(-1, 2):
                j = 2 * cj + dj
                if j >= 0 and j <= ny:
                    for di in range(-1, 2):
                        i = 2 * ci + di
                        if i >= 0 and i <= nx:
                            w = coarse_weight(i, ci) * coarse_weight(j, cj) * coarse_weight(k, ck)
                            acc += w * fine[node_index(k, j, i, ny, nx)]
    coarse[cn] = wp.cw_mul(acc, free_vec(bits))


@wp.kernel
def coarsen_scale_kernel(fine: wp.array3d[wp.float64], coarse: wp.array3d[wp.float64]):
    """A coarse voxel's stiffness scale: the mean over its 8 children (0 beyond the fine grid)."""
    k, j, i = wp.tid()
    nz = fine.shape[0]
    ny = fine.shape[1]
    nx = fine.shape[2]
    s = wp.float64(0.0)
    for c in range(8):
        fx = 2 * i + (c & 1)
        fy = 2 * j + ((c >> 1) & 1)
        fz = 2 * k + ((c >> 2) & 1)
        if fx < nx and fy < ny and fz < nz:
            s += fine[fz, fy, fx]
    coarse[k, j, i] = s / wp.float64(8.0)


@wp.kernel
def coarsen_bits_kernel(
    fixed: wp.array[wp.uint8],
    nz: int,
    ny: int,
    nx: int,
    cny: int,
    cnx: int,
    cfixed: wp.array[wp.uint8],
):
    """The fixed bits of a coarse node: those of the fine nodes ``f`` with ``ceil(f / 2)`` on it."""
    ck, cj, ci = wp.tid()
    bits = int(0)  # noqa: UP018 (a Warp int the loop may reassign)
    for c in range(8):
        k = 2 * ck - ((c >> 2) & 1)
        j = 2 * cj - ((c >> 1) & 1)
        i = 2 * ci - (c & 1)
        if k >= 0 and k <= nz and j >= 0 and j <= ny and i >= 0 and i <= nx:
            bits = bits | int(fixed[node_index(k, j, i, ny, nx)])
    cfixed[node_index(ck, cj, ci, cny, cnx)] = wp.uint8(bits)


@wp.kernel
def free_bits_kernel(
    active: wp.array[wp.uint8], fixed: wp.array[wp.uint8], free: wp.array[wp.uint8]
):
    """``free = 7 & ~fixed`` at active nodes, 0 elsewhere."""
    n = wp.tid()
    bits = int(0)  # noqa: UP018 (a Warp int the loop may reassign)
    if active[n] != wp.uint8(0):
        bits = 7 & ~int(fixed[n])
    free[n] = wp.uint8(bits)


@wp.kernel
def dense_apply_kernel(
    a: wp.array2d[wp.float64],
    nodes: wp.array[int],
    r: wp.array[wp.vec3d],
    x: wp.array[wp.vec3d],
):
    """``x[nodes] = a @ r[nodes]`` with ``a`` of shape ``(3 m, 3 m)`` over the ``m`` nodes
    (the coarsest level's inverse)."""
    t = wp.tid()
    acc = wp.vec3d()
    for q in range(nodes.shape[0]):
        v = r[nodes[q]]
        for c in range(3):
            acc += (
                wp.vec3d(a[3 * t, 3 * q + c], a[3 * t + 1, 3 * q + c], a[3 * t + 2, 3 * q + c])
                * v[c]
            )
    x[nodes[t]] = acc


# ---------------------------------------------------------------- stress


@wp.kernel
def voxel_stress_kernel(
    u: wp.array[wp.vec3d],
    scale: wp.array3d[wp.float64],
    cells: wp.array[wp.vec3i],
    voxel: wp.float64,
    lame: wp.vec2d,
    von_mises_out: wp.array[wp.float64],
):
    """Von Mises stress at the centre of voxel ``cells[t] = (z, y, x)`` from its 8 corners."""
    t = wp.tid()
    c = cells[t]
    ny = scale.shape[1]
    nx = scale.shape[2]
    grad = wp.mat33d()
    q = wp.float64(0.25) / voxel
    for b in range(8):
        bx = b & 1
        by = (b >> 1) & 1
        bz = (b >> 2) & 1
        g = wp.vec3d(
            wp.float64(2 * bx - 1) * q, wp.float64(2 * by - 1) * q, wp.float64(2 * bz - 1) * q
        )
        grad += wp.outer(u[node_index(c[0] + bz, c[1] + by, c[2] + bx, ny, nx)], g)
    strain = wp.float64(0.5) * (grad + wp.transpose(grad))
    one = wp.identity(n=3, dtype=wp.float64)
    sigma = scale[c[0], c[1], c[2]] * (
        wp.float64(2.0) * lame[1] * strain + lame[0] * wp.trace(strain) * one
    )
    dev = sigma - wp.trace(sigma) / wp.float64(3.0) * one
    von_mises_out[t] = wp.sqrt(wp.float64(1.5) * wp.ddot(dev, dev))
