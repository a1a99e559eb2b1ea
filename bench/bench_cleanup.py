"""Island cleanup of a CUDA run: union-find on the GPU against SciPy's labels on the host.

``scaffold generate`` on CUDA cleans the field where it is (``LABEL_ON_DEVICE``); the baseline
copies it to the host, labels it with SciPy and copies it back. Both runs are whole ``generate``
jobs in the same process (warm-up first), so their reports must agree on everything but time.

    python bench/bench_cleanup.py [--grid 512] [--device cuda]
"""

from __future__ import annotations

import argparse
import time


def run(grid: int, device: str, on_device: bool) -> tuple[float, dict]:
    import scaffold.generation.generate as g
    from scaffold.design.specs import Domain, Grid, Lattice

    g.LABEL_ON_DEVICE = on_device
    lattice = Lattice(surface="gyroid", kind="network", porosity=0.7, cell_size=1.25)
    domain = Domain.box(10, 10, 10)
    t = time.perf_counter()
    result = g.generate(lattice, domain, Grid.covering(domain, nodes=grid), device=device)
    return time.perf_counter() - t, result.report


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=512, help="nodes along the longest edge")
    ap.add_argument("--device", default="cuda")
    args = ap.parse_args()
    run(64, args.device, True)  # compile and warm both paths
    run(64, args.device, False)
    print(f"gyroid network, porosity 0.7, 10 mm cube, cell 1.25 mm, {args.grid}^3, {args.device}")
    print("| cleanup | wall s | islands s | field s | mesh s | triangles | bodies | porosity |")
    print("|---|---|---|---|---|---|---|---|")
    for label, flag in (("SciPy on the host (baseline)", False), ("union-find on device", True)):
        wall, r = run(args.grid, args.device, flag)
        tm = r["timings_s"]
        print(
            f"| {label} | {wall:.2f} | {tm['islands']:.2f} | {tm['field']:.2f} | "
            f"{tm['mesh']:.2f} | {r['triangles']:,} | {r['bodies']} | {r['porosity_voxel']:.5f} |"
        )


if __name__ == "__main__":
    main()
