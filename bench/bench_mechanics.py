"""Timings, memory and discretisation error of ``scaffold mechanics`` (voxel finite elements).

0. ``--part``: the matrix-free solver (``mg-cg``, the default) against the assembled warp.fem
   matrix with PyAMG (``amg-cg``, the previous CPU default) on the whole part: a gyroid network
   (porosity 0.7, 2.5 mm cells) filling a 10 mm cube, compression along z, at several voxels.
   Every case runs in a fresh process (after one that warms Warp's kernel cache), so each peak
   RSS is that case's own; CG iterations to relative residual 1e-8.

1. Solvers on the same projected system (a gyroid-network block between platens): Warp's CG
   (``warp.optim.linear.cg``, diagonal preconditioner) as the baseline, against SciPy's CG with
   a block-Jacobi preconditioner, both to relative residual 1e-8, same process.
2. Stage timings and peak memory (process RSS high-water mark, sizes ascending) of a full
   compression check for finer analysis voxels.
3. Discretisation: the homogenised modulus of a gyroid-network unit cell (porosity 0.7) against
   voxels per cell, a nested refinement of a stepped bar, and the Gibson-Ashby fit at two
   resolutions.

Warp's module cache is warmed first; the device is synchronised before each clock read.

    python bench/bench_mechanics.py [--device cpu] [--quick]
    python bench/bench_mechanics.py --part [--voxels 0.2 0.1] [--baseline-voxels 0.2 0.1]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import time

import numpy as np


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def peak_device_mb(device) -> float:
    """High-water mark of Warp's CUDA memory pool (MB); 0 on the CPU."""
    import warp as wp

    if not str(device).startswith("cuda"):
        return 0.0
    return wp.get_mempool_used_mem_high(device) / 2**20


def gyroid_block(voxel: float, size: float = 5.0, cell: float = 2.5, device="cpu"):
    from scaffold.design.specs import Domain, Lattice
    from scaffold.mechanics.model import voxelize_design

    lattice = Lattice(surface="gyroid", kind="network", porosity=0.7, cell_size=cell)
    return voxelize_design(lattice, Domain.box(size, size, size), voxel=voxel, device=device)


def solver_comparison(device, voxel, material, solvers=("warp-cg", "scipy-cg", "amg-cg")):
    from scaffold.mechanics.elasticity import compress

    model = gyroid_block(voxel, device=device)
    rows = []
    for solver in solvers:
        t = time.perf_counter()
        r = compress(model, material, axis="z", solver=solver, device=device)
        total = time.perf_counter() - t
        rows.append(
            (
                solver,
                len(r.mesh.positions),
                r.iterations,
                r.timings_s["solve"],
                total,
                r.youngs_modulus_mpa,
            )
        )
    return rows


def sizes(device, voxels, material, solver=None):
    from scaffold.mechanics.elasticity import compress

    rows = []
    for voxel in voxels:
        t = time.perf_counter()
        model = gyroid_block(voxel, device=device)
        t_vox = time.perf_counter() - t
        r = compress(model, material, axis="z", device=device, solver=solver)
        rows.append(
            (
                voxel,
                int(model.solid.sum()),
                len(r.mesh.positions),
                r.iterations,
                t_vox,
                # the assembly (warp.fem), or the mesh and multigrid setup (matrix-free)
                r.timings_s.get(
                    "assemble", r.timings_s.get("mesh", 0) + r.timings_s.get("setup", 0)
                ),
                r.timings_s["solve"],
                r.timings_s["stress"],
                peak_rss_mb(),
                peak_device_mb(device),
                r.youngs_modulus_mpa,
            )
        )
    return rows


def unit_cell_refinement(device, per_cell, material, grids=8):
    """E_z/E_s of one gyroid-network cell on the plain grid, and the mean over shifted grids."""
    from scaffold.design.specs import Lattice
    from scaffold.mechanics.elasticity import homogenize, homogenize_lattice
    from scaffold.mechanics.model import voxelize_unit_cell

    lattice = Lattice(surface="gyroid", kind="network", porosity=0.7, cell_size=1.0)
    rows = []
    for n in per_cell:
        t = time.perf_counter()
        model = voxelize_unit_cell(lattice, voxels_per_cell=n, device=device)
        h = homogenize(model, material, device=device)
        t_one = time.perf_counter() - t
        t = time.perf_counter()
        avg = homogenize_lattice(lattice, material, voxels_per_cell=n, grids=grids, device=device)
        e_avg = np.mean([avg.engineering_constants()[f"E_{a}_mpa"] for a in "xyz"])
        rows.append(
            (
                n,
                model.relative_density,
                h.engineering_constants()["E_z_mpa"] / material.youngs_modulus_mpa,
                h.iterations,
                t_one,
                e_avg / material.youngs_modulus_mpa,
                avg.modulus_spread,
                time.perf_counter() - t,
            )
        )
    return rows


def stepped_bar(device, levels, material):
    from scaffold.mechanics.elasticity import compress
    from scaffold.mechanics.model import VoxelModel

    rows = []
    for r in levels:
        s = np.zeros((4 * r, 2 * r, 2 * r), bool)
        s[: 2 * r] = True
        s[2 * r :, :r, :r] = True
        t = time.perf_counter()
        res = compress(VoxelModel(solid=s, voxel=1.0 / r), material, axis="z", device=device)
        rows.append((r, res.youngs_modulus_mpa, time.perf_counter() - t))
    return rows


def part_case(solver: str, voxel: float, device: str, size: float = 10.0) -> dict:
    """One whole-part compression (in this process): the row of table 0."""
    import warnings

    from scaffold.mechanics.elasticity import compress
    from scaffold.mechanics.materials import Material

    material = Material(name="E=1000", youngs_modulus_mpa=1000.0, poisson_ratio=0.3)
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = gyroid_block(voxel, size=size, device=device)
    t_vox = time.perf_counter() - t
    t = time.perf_counter()
    r = compress(model, material, axis="z", solver=solver, device=device, tol=1e-8)
    total = time.perf_counter() - t
    return {
        "solver": solver,
        "voxel_mm": voxel,
        "shape": list(model.shape),
        "voxels": int(model.solid.size),
        "solid_voxels": int(model.solid.sum()),
        "nodes": len(r.mesh.positions),
        "iterations": r.iterations,
        "voxelise_s": t_vox,
        "timings_s": r.timings_s,
        "total_s": total,
        "peak_rss_mb": peak_rss_mb(),
        "peak_gpu_pool_mb": peak_device_mb(device),
        "youngs_modulus_mpa": r.youngs_modulus_mpa,
        "residual": r.residual,
    }


def part_table(device: str, voxels, baseline_voxels, size: float = 10.0) -> list[dict]:
    """Table 0: each case in a fresh process; the assembled baseline at ``baseline_voxels``."""
    import json
    import subprocess
    import sys

    def run(solver, voxel):
        out = subprocess.run(
            [sys.executable, __file__, "--case", solver, str(voxel), "--device", device,
             "--size", str(size)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        row = json.loads(out.stdout.strip().splitlines()[-1])
        print("ROW " + json.dumps(row), flush=True)  # kept if a later case fails or times out
        return row

    # the assembled baseline: PyAMG-preconditioned CG on the host, warp.fem's CG on CUDA
    baseline = "amg-cg" if str(device) == "cpu" else "warp-cg"
    run("mg-cg", 0.4)  # warm Warp's kernel cache (compiles), not reported
    rows = [run("mg-cg", v) for v in voxels]
    rows += [run(baseline, v) for v in baseline_voxels]
    return rows


def print_part_table(rows) -> None:
    print(
        "| solver | voxel mm | voxels | solid voxels | nodes | CG iters | voxelise s | setup s "
        "| solve s | stress s | total s | peak RSS MB | peak GPU pool MB | E MPa |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        t = r["timings_s"]
        setup = t.get("setup", 0.0) + t.get("mesh", 0.0) + t.get("assemble", 0.0)
        print(
            f"| {r['solver']} | {r['voxel_mm']:g} | {r['voxels']:,} | {r['solid_voxels']:,} "
            f"| {r['nodes']:,} | {r['iterations']} | {r['voxelise_s']:.2f} | {setup:.2f} "
            f"| {t['solve']:.2f} | {t['stress']:.2f} | {r['total_s']:.2f} "
            f"| {r['peak_rss_mb']:.0f} | {r['peak_gpu_pool_mb']:.0f} "
            f"| {r['youngs_modulus_mpa']:.4f} |"
        )


def main():
    import scipy
    import warp

    from scaffold.mechanics.curve import modulus_curve
    from scaffold.mechanics.materials import Material

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true", help="smaller sizes")
    ap.add_argument(
        "--voxels",
        type=float,
        nargs="+",
        help="analysis voxels (mm) of table 2, overriding the default",
    )
    ap.add_argument("--part", action="store_true", help="only table 0 (the whole part)")
    ap.add_argument(
        "--baseline-voxels",
        type=float,
        nargs="*",
        default=[0.2, 0.1],
        help="voxels (mm) of table 0's assembled amg-cg baseline (default 0.2 0.1)",
    )
    ap.add_argument("--size", type=float, default=10.0, help="edge of the part (mm), table 0")
    ap.add_argument("--case", nargs=2, metavar=("SOLVER", "VOXEL"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    material = Material(name="E=1000", youngs_modulus_mpa=1000.0, poisson_ratio=0.3)
    dev = args.device
    if args.case:
        import json

        print(json.dumps(part_case(args.case[0], float(args.case[1]), dev, args.size)))
        return
    if args.part:
        import datetime

        print(
            f"device {dev}; {datetime.date.today()}; warp {warp.__version__}, scipy "
            f"{scipy.__version__}, numpy {np.__version__}, Python {platform.python_version()}, "
            f"{platform.machine()}, {os.cpu_count()} CPUs, load average "
            f"{' '.join(f'{v:.1f}' for v in os.getloadavg())}"
        )
        print(f"\n0. whole part: gyroid network, porosity 0.7, cell 2.5 mm, {args.size:g} mm cube")
        rows = part_table(dev, args.voxels or (0.2, 0.1333, 0.1), args.baseline_voxels, args.size)
        print_part_table(rows)
        print(f"load average after: {' '.join(f'{v:.1f}' for v in os.getloadavg())}")
        return

    # warm Warp's module cache (kernel compiles) on a small problem
    solver_comparison(dev, 0.4, material)

    print(
        f"device {dev}; warp {warp.__version__}, scipy {scipy.__version__}, numpy "
        f"{np.__version__}, Python {platform.python_version()}, {platform.machine()}"
    )
    print("\n1. solvers, gyroid network 5 mm block, cell 2.5 mm, porosity 0.7")
    print("| voxel mm | solver | nodes | iterations | solve s | total s | E MPa |")
    print("|---|---|---|---|---|---|---|")
    for voxel, solvers in (
        (0.25, ("warp-cg", "scipy-cg", "amg-cg")),
        (0.125, ("scipy-cg", "amg-cg")),
    ):
        for row in solver_comparison(dev, voxel, material, solvers):
            print("| {} | {} | {:,} | {} | {:.2f} | {:.2f} | {:.3f} |".format(voxel, *row))

    voxels = (0.25, 0.1667, 0.125) if args.quick else (0.25, 0.1667, 0.125, 0.1)
    voxels = tuple(args.voxels) if args.voxels else voxels
    print(
        "\n2. full check, same block, default solver (mg-cg: 'assemble' is its mesh and setup); "
        "peak RSS is the process high-water mark"
    )
    print(
        "| voxel mm | solid voxels | nodes | CG iters | voxelise s | assemble s | solve s "
        "| stress s | peak RSS MB | peak GPU pool MB | E MPa |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    fmt = (
        "| {:.4g} | {:,} | {:,} | {} | {:.2f} | {:.2f} | {:.2f} | {:.2f} | {:.0f} | {:.0f} "
        "| {:.2f} |"
    )
    for row in sizes(dev, voxels, material):
        print(fmt.format(*row))
    if dev.startswith("cuda"):
        print("\n2b. the same, solved on this machine's CPU with amg-cg (baseline, same process)")
        print(
            "| voxel mm | solid voxels | nodes | CG iters | voxelise s | assemble s | solve s "
            "| stress s | peak RSS MB | peak GPU pool MB | E MPa |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for row in sizes(dev, voxels, material, solver="amg-cg"):
            print(fmt.format(*row))

    per_cell = (8, 12, 16, 20) if args.quick else (8, 12, 16, 20, 24, 32)
    print(
        "\n3a. gyroid network unit cell, porosity 0.7, homogenised, against voxels/cell: "
        "plain grid, and the mean of 8 shifted grids"
    )
    print(
        "| voxels/cell | rel. density | E_z/E_s, plain grid | CG iters (6 solves) | s "
        "| E/E_s, 8 grids | spread between grids | s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for row in unit_cell_refinement(dev, per_cell, material):
        print("| {} | {:.4f} | {:.5f} | {} | {:.2f} | {:.5f} | {:.1%} | {:.1f} |".format(*row))

    print("\n3b. stepped bar (nested refinement), E MPa")
    print("| voxels/mm | E MPa | s |")
    print("|---|---|---|")
    for row in stepped_bar(dev, (1, 2, 4, 8), material):
        print("| {} | {:.3f} | {:.2f} |".format(*row))

    print("\n3c. Gibson-Ashby fit, gyroid network, porosities 0.5 0.6 0.7 0.8")
    print("| voxels/cell | C | n | R^2 | s |")
    print("|---|---|---|---|---|")
    for n in (12, 16) if args.quick else (12, 16, 24):
        t = time.perf_counter()
        c = modulus_curve(
            "gyroid",
            "network",
            porosities=[0.5, 0.6, 0.7, 0.8],
            voxels_per_cell=n,
            material=material,
            device=dev,
        )
        print(
            f"| {n} | {c.constant:.3f} | {c.exponent:.3f} | {c.r_squared:.4f} | "
            f"{time.perf_counter() - t:.1f} |"
        )


if __name__ == "__main__":
    main()
