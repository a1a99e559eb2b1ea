"""Gallery: cross-sections of graded scaffolds, as a PNG.

Three designs side by side, each cut through its middle: a gyroid whose porosity rises along z
(linear:z:0.5:0.85), a cylinder graded radially from a dense core to an open rim
(radial:0.5:0.85), and a gyroid core blended into a Schwarz-D shell. Below each, the achieved vs
target porosity per region.

    python docs/examples/graded_cross_section.py -o graded.png [--voxel 0.08]
"""

from __future__ import annotations

import argparse

import numpy as np


def designs():
    from scaffold.design.grading import Blend
    from scaffold.design.specs import Domain, Lattice

    return [
        (
            "linear:z:0.5:0.85 (x-z cut)",
            Lattice(surface="gyroid", porosity="linear:z:0.5:0.85", cell_size=2.0),
            Domain.box(8, 8, 12),
            "xz",
        ),
        (
            "radial:0.5:0.85 (x-y cut)",
            Lattice(surface="gyroid", porosity="radial:0.5:0.85", cell_size=2.0),
            Domain.cylinder(12, 4),
            "xy",
        ),
        (
            "gyroid core -> Schwarz-D shell",
            Lattice(
                surface="gyroid",
                porosity=0.7,
                cell_size=2.0,
                blend=Blend(surface="schwarz-d", direction="radial", position=3.5, width=1.5),
            ),
            Domain.cylinder(12, 4),
            "xy",
        ),
    ]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("-o", "--output", default="graded.png")
    ap.add_argument("--voxel", type=float, default=0.08)
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scaffold.design.specs import Grid
    from scaffold.generation.generate import GradedBuilder
    from scaffold.io.files import atomic_write

    fig, axes = plt.subplots(2, 3, figsize=(13, 8), gridspec_kw={"height_ratios": [3, 1.4]})
    for col, (title, lattice, domain, cut) in enumerate(designs()):
        grid = Grid.covering(domain, voxel=args.voxel)
        builder = GradedBuilder(lattice, domain, grid, region_size=2.0)
        field = builder.evaluate("cpu")
        builder.measure(field)
        f = field.numpy()
        nz, ny, nx = f.shape
        if cut == "xz":
            image, extent = (
                f[:, ny // 2, :],
                [
                    grid.origin[0],
                    grid.origin[0] + nx * grid.voxel,
                    grid.origin[2],
                    grid.origin[2] + nz * grid.voxel,
                ],
            )
            labels = ("x mm", "z mm")
        else:
            image, extent = (
                f[nz // 2],
                [
                    grid.origin[0],
                    grid.origin[0] + nx * grid.voxel,
                    grid.origin[1],
                    grid.origin[1] + ny * grid.voxel,
                ],
            )
            labels = ("x mm", "y mm")
        ax = axes[0, col]
        ax.imshow(image <= 0, origin="lower", extent=extent, cmap="Greys", interpolation="nearest")
        ax.set(title=title, xlabel=labels[0], ylabel=labels[1])
        reg = builder.regions
        ok = reg.volume > 0.2 * reg.volume.max()
        ax2 = axes[1, col]
        idx = np.arange(ok.sum())
        ax2.bar(idx - 0.2, reg.target[ok], 0.4, label="target")
        ax2.bar(idx + 0.2, reg.achieved[ok], 0.4, label="achieved")
        ax2.set(ylim=(0.4, 0.95), xlabel="region (2 mm boxes)", ylabel="porosity")
        ax2.legend(loc="lower right", fontsize=8)
    fig.suptitle("warp-scaffold: graded scaffolds (black = solid)")
    fig.tight_layout()
    with atomic_write(args.output, "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
