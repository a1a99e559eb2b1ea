"""Mapped TPMS field (BVH + Newton inverse map in Warp) against a NumPy + SciPy baseline.

Both evaluate the same thing on the same voxel grid: a gyroid network mapped into a perturbed
``n x n x n`` hex lattice over a 10 mm cube (inner nodes moved by up to 15 % of an element), one
cell per element, at one uniform level. The baseline finds candidate elements with a SciPy
``cKDTree`` of element centres (the 8 nearest), inverts every candidate's trilinear map with
vectorised NumPy Newton steps, keeps the one that contains the node, and evaluates the gyroid;
it skips the boundary cap and the per-element porosity counts that ours also computes. The
fields are compared at interior nodes (one element away from the boundary) where the baseline
found an element; the baseline's nearest-centre candidates can miss the containing element of a
sheared element (those nodes show as disagreeing; ours searches every box that holds the node).
Warp's module cache is warmed first; each timing is the best of ``--repeat`` runs, after
``wp.synchronize``.

    python bench/bench_hexmap.py --elements 4 8 --voxel 0.2 --repeat 2
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np


def perturbed_lattice(n: int, size: float = 10.0, seed: int = 0):
    from scaffold.mapping.hexmesh import HexMesh, boundary_nodes, structured_lattice

    m = structured_lattice((size,) * 3, (n,) * 3)
    inner = ~boundary_nodes(m)
    p = m.points.copy()
    amp = 0.15 * size / n
    p[inner] += np.random.default_rng(seed).uniform(-amp, amp, (int(inner.sum()), 3))
    return HexMesh(points=p, cells=m.cells, source=f"perturbed {n}^3")


def baseline(mesh, grid, level: float, k: int = 8):
    """NumPy/SciPy reference of the mapped field: (nz, ny, nx) float32, NaN outside."""
    from scipy.spatial import cKDTree

    from scaffold.mapping.hexmesh import CORNER_SIGNS

    nz, ny, nx = grid.shape
    o, h = np.asarray(grid.origin), grid.voxel
    z, y, x = np.meshgrid(
        *(o[a] + h * np.arange(s) for a, s in ((2, nz), (1, ny), (0, nx))), indexing="ij"
    )
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    corners = mesh.corners
    tree = cKDTree(corners.mean(axis=1))
    _, cand = tree.query(pts, k=min(k, mesh.n_elements))
    out = np.full(len(pts), np.nan)
    best = np.full(len(pts), np.inf)
    signs = CORNER_SIGNS
    for c in range(cand.shape[1]):
        e = cand[:, c]
        cx = corners[e]  # (P, 8, 3)
        xi = np.zeros((len(pts), 3))
        for _ in range(8):
            f = 1.0 + signs[None] * xi[:, None, :]  # (P, 8, 3)
            n = f.prod(axis=2) / 8.0
            r = np.einsum("pi,pij->pj", n, cx) - pts
            grad = np.empty_like(f)
            grad[..., 0] = signs[None, :, 0] * f[..., 1] * f[..., 2] / 8
            grad[..., 1] = signs[None, :, 1] * f[..., 0] * f[..., 2] / 8
            grad[..., 2] = signs[None, :, 2] * f[..., 0] * f[..., 1] / 8
            jac = np.einsum("pir,pic->prc", cx, grad)
            xi = xi - np.linalg.solve(jac, r[..., None])[..., 0]
        m = np.abs(xi).max(axis=1)
        take = (m <= 1 + 1e-6) & (m < best)
        q = np.pi * (xi[take] + 1)
        phi = (
            np.sin(q[:, 0]) * np.cos(q[:, 1])
            + np.sin(q[:, 1]) * np.cos(q[:, 2])
            + np.sin(q[:, 2]) * np.cos(q[:, 0])
        )
        out[take] = phi - level
        best[take] = m[take]
    return out.reshape(grid.shape).astype(np.float32)


def ours(mesh, grid, level: float):
    from scaffold.mapping.mapped import MappedDesign, _FieldEvaluator
    from scaffold.runtime.device import warp

    wp = warp()
    ev = _FieldEvaluator(mesh, MappedDesign(surface="gyroid"), grid, "cpu")
    ev.evaluate(np.full(len(mesh.points), level))
    ev.counts()
    wp.synchronize()
    return ev.field.numpy(), ev.element.numpy()


def best_of(fn, repeat):
    times, value = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - t)
    return min(times), value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--elements", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--voxel", type=float, default=0.2)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()

    import scipy

    from scaffold.mapping.mapped import _grid_for
    from scaffold.runtime.device import warp

    wp = warp()
    level = -0.6
    warm = perturbed_lattice(2)
    ours(warm, _grid_for(warm, 1.0), level)  # compile / load the kernels
    print(
        f"# CPU, {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
        f"warp {wp.__version__}, numpy {np.__version__}, scipy {scipy.__version__}"
    )
    print(
        "| elements | grid nodes | baseline s | ours s | speed-up | nodes agreeing (< 1e-3) "
        "| median abs diff | nodes/s (ours) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for n in args.elements:
        mesh = perturbed_lattice(n)
        grid = _grid_for(mesh, args.voxel)
        tb, ref = best_of(lambda: baseline(mesh, grid, level), args.repeat)  # noqa: B023
        to, (field, element) = best_of(lambda: ours(mesh, grid, level), args.repeat)  # noqa: B023
        # compare away from the boundary cap (ours closes the outside off; the baseline does not)
        lo, hi = mesh.bounds
        o, h = np.asarray(grid.origin), grid.voxel
        nz, ny, nx = grid.shape
        z, y, x = np.meshgrid(
            *(o[a] + h * np.arange(s) for a, s in ((2, nz), (1, ny), (0, nx))), indexing="ij"
        )
        margin = 10.0 / n
        inner = (
            (x > lo[0] + margin)
            & (x < hi[0] - margin)
            & (y > lo[1] + margin)
            & (y < hi[1] - margin)
            & (z > lo[2] + margin)
            & (z < hi[2] - margin)
        )
        ok = inner & np.isfinite(ref) & (element >= 0)
        diff = np.abs(field[ok] - ref[ok])
        agree = f"{np.mean(diff < 1e-3):.4%}" if diff.size else "n/a (no interior node)"
        median = f"{np.median(diff):.1e}" if diff.size else "n/a"
        print(
            f"| {n}^3 | {grid.nodes:,} | {tb:.2f} | {to:.3f} | {tb / to:.0f}x | {agree} | "
            f"{median} | {grid.nodes / to:,.0f} |"
        )


if __name__ == "__main__":
    main()
