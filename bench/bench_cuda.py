"""CUDA path: TPMS field and Warp marching cubes at 512^3-1024^3, against NumPy in the same run.

Needs only Warp, NumPy and SciPy (the GPU machine's path). Stages timed after a warm-up, with the
device synchronised before each clock read:

* field: ``solid_field`` (gyroid network, porosity 0.7, 8 cells per side) on the GPU, against the
  same field evaluated with NumPy's separable broadcasting on the CPU (the baseline);
* mesh: Warp's dense marching cubes per z-brick (it refuses grids above about 894^3, so 1024^3
  runs as bricks sharing a node plane), vertices and faces copied to host memory and converted
  to mm;
* disk: the triangles written as binary STL.

    python bench/bench_cuda.py --nodes 512 1024 --out /tmp
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

MAX_WARP_MC_NODES = 894**3


def numpy_gyroid(n: int, h: float, cell: float, level: float) -> np.ndarray:
    x = (-h + h * np.arange(n, dtype=np.float32)) * np.float32(2 * np.pi / cell)
    s, c = np.sin(x), np.cos(x)
    f = s[None, None, :] * c[None, :, None]
    f = f + s[None, :, None] * c[:, None, None]
    f += s[:, None, None] * c[None, None, :]
    f -= np.float32(level)
    return f


def fused_stages(wp, dev, field, grid) -> dict:
    """The fused extraction (``scaffold.meshing.marching_cubes.fused_extract``) timed by stage: on
    the GPU, then copied to ordinary (pageable) host memory, then to pinned host buffers."""
    from scaffold.meshing.marching_cubes import fused_extract

    fused_extract(field[:8], grid.origin, grid.voxel)  # warm: compile
    wp.synchronize_device(dev)
    best = {}
    for _ in range(3):
        t = time.perf_counter()
        points, faces = fused_extract(field, grid.origin, grid.voxel)
        wp.synchronize_device(dev)
        best["extract"] = min(best.get("extract", 1e9), time.perf_counter() - t)
        t = time.perf_counter()
        host = (points.numpy(), faces.numpy())
        best["pageable"] = min(best.get("pageable", 1e9), time.perf_counter() - t)
        del host
        t = time.perf_counter()
        pp = wp.empty(points.shape, dtype=points.dtype, device="cpu", pinned=True)
        pf = wp.empty(faces.shape, dtype=faces.dtype, device="cpu", pinned=True)
        best["pin_alloc"] = min(best.get("pin_alloc", 1e9), time.perf_counter() - t)
        t = time.perf_counter()
        wp.copy(pp, points)
        wp.copy(pf, faces)
        wp.synchronize_device(dev)
        best["pinned"] = min(best.get("pinned", 1e9), time.perf_counter() - t)
        del pp, pf
    best["triangles"], best["vertices"] = len(faces), len(points)
    best["gb"] = (points.capacity + faces.capacity) / 1e9
    del points, faces
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--nodes", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--out", default=tempfile.gettempdir())
    ap.add_argument("--no-disk", action="store_true")
    args = ap.parse_args()

    from scaffold.design.specs import Domain, Grid, Lattice
    from scaffold.fields.calibration import calibrate
    from scaffold.fields.solid import solid_field, voxel_porosity
    from scaffold.io.mesh import stl_stream
    from scaffold.meshing.marching_cubes import marching_cubes
    from scaffold.runtime.device import resolve_device, warp

    wp = warp()
    dev = resolve_device("cuda")
    name = wp.get_device(dev).name
    print(
        f"# CUDA path — {name}, warp {wp.__version__}, numpy {np.__version__}, "
        f"{platform.python_version()}, {time.strftime('%Y-%m-%d')}"
    )
    print(
        "| nodes | numpy field s | warp field s | ratio | porosity kernel s | mesh s "
        "(bricks) | field+mesh to host s | triangles | STL write s (GB) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    cal = calibrate("gyroid", "network")
    level = float(cal.level_for(0.7))
    for n in args.nodes:
        size = 10.0
        domain = Domain.box(size, size, size)
        lattice = Lattice(surface="gyroid", porosity=0.7, cell_size=size / 8)
        grid = Grid.covering(domain, voxel=size / (n - 3))
        field = wp.empty(grid.shape, dtype=float, device=dev)
        solid_field(lattice, domain, grid, level=level, out=field)  # warm
        wp.synchronize_device(dev)
        t = time.perf_counter()
        solid_field(lattice, domain, grid, level=level, out=field)
        wp.synchronize_device(dev)
        t_field = time.perf_counter() - t

        t = time.perf_counter()
        base = numpy_gyroid(grid.shape[0], grid.voxel, size / 8, level)
        t_numpy = time.perf_counter() - t
        del base

        t = time.perf_counter()
        counts = voxel_porosity(field, domain, grid)
        t_por = time.perf_counter() - t

        fused = fused_stages(wp, dev, field, grid)

        rows = max(2, MAX_WARP_MC_NODES // (grid.shape[1] * grid.shape[2]))
        bricks = []
        z0 = 0
        while z0 < grid.shape[0] - 1:
            z1 = min(z0 + rows - 1, grid.shape[0] - 1)
            bricks.append((z0, z1))
            z0 = z1
        marching_cubes(field[bricks[0][0] : bricks[0][0] + 8], grid, backend="warp")  # warm
        wp.synchronize_device(dev)
        t = time.perf_counter()
        meshes = [marching_cubes(field[a : b + 1], grid, backend="warp", z0=a) for a, b in bricks]
        wp.synchronize_device(dev)
        t_mesh = time.perf_counter() - t
        tris = sum(len(m.faces) for m in meshes)
        disk = ""
        if not args.no_disk:
            path = Path(args.out) / f"bench_cuda_{n}.stl"
            t = time.perf_counter()
            with stl_stream(path) as add:
                for m in meshes:
                    add(m)
            t_disk = time.perf_counter() - t
            disk = f"{t_disk:.2f} ({path.stat().st_size / 1e9:.2f})"
            path.unlink()
        print(
            f"| {n}^3 | {t_numpy:.3f} | {t_field:.4f} | {t_numpy / t_field:.0f}x | "
            f"{t_por:.4f} | {t_mesh:.3f} ({len(bricks)}) | {t_field + t_mesh:.3f} | "
            f"{tris:,} | {disk} |  porosity {counts.porosity:.4f}"
        )
        print(
            f"|   fused {n}^3 | extract on GPU {fused['extract']:.4f} s | to pageable host "
            f"{fused['pageable']:.4f} s | to pinned host {fused['pinned']:.4f} s (allocating it "
            f"{fused['pin_alloc']:.3f} s) | field + extract + pinned copy "
            f"{t_field + fused['extract'] + fused['pinned']:.4f} s | {fused['triangles']:,} "
            f"triangles, {fused['vertices']:,} vertices, {fused['gb']:.2f} GB |"
        )
        del meshes, field


if __name__ == "__main__":
    main()
