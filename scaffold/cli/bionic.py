"""``scaffold bionic CT_INPUT`` (the bionic scaffold of Shi et al. 2018) and ``--hex-mesh``.

``bionic`` runs the seed paper's whole method on a CT volume: segment bone, measure the local
porosity and pore size, fill the bone's outer shape with a hexahedral mesh (boundary nodes on the
shape's surface), move the inner nodes so element size follows the pore size, map one TPMS cell
into each element with the bone's local porosity as its target, and write a watertight mesh, a
JSON report comparing the scaffold's porosity and pore-size distribution with the bone's, and a
PNG figure.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from scaffold.design.surfaces import KIND_NAMES, SURFACE_NAMES


def add_hex_mesh_arguments(p: argparse.ArgumentParser) -> None:
    """``--hex-mesh`` options of ``scaffold generate``."""
    g = p.add_argument_group("hexahedral mesh (TPMS cells mapped into its elements)")
    g.add_argument(
        "--hex-mesh",
        metavar="FILE",
        help="8-node hex mesh in mm (.vtu, .vtk, .msh, .inp, ... via meshio): one TPMS cell per "
        "element; per-element 'porosity' cell data, if the file has it, overrides --porosity; "
        "--cell-size and the domain options are not used",
    )
    g.add_argument(
        "--cells-per-element",
        type=int,
        nargs="+",
        default=[1],
        metavar="N",
        help="TPMS periods per element, one value or three (alpha beta gamma); default 1",
    )


def _cells_per_element(values) -> tuple[int, int, int]:
    if len(values) not in (1, 3):
        raise ValueError(f"--cells-per-element takes one value or three, got {len(values)}")
    return tuple(values) * 3 if len(values) == 1 else tuple(values)


def hex_mesh_summary(report: dict) -> str:
    """Extra summary lines for a mapped scaffold (per-element porosity)."""
    hm = report["hex_mesh"]
    return (
        f"hex mesh  {hm['source']}: {hm['elements']} elements, min scaled Jacobian "
        f"{hm['scaled_jacobian_min']:.2f}; per-element porosity worst error "
        f"{report['element_error_max']:.4f} (element {report['element_error_worst']})"
    )


def run_hex_mesh(args) -> int:
    """``scaffold generate --hex-mesh FILE ...``."""
    from scaffold.cli.common import check_output_paths, stage_progress, summary
    from scaffold.io.files import write_json
    from scaffold.io.hexmesh import read_hex_mesh
    from scaffold.io.mesh import export_mesh, exporter_for
    from scaffold.mapping.mapped import MappedDesign, _min_edge, generate_mapped

    exporter_for(args.output, ascii_stl=args.ascii)
    check_output_paths(args.output, args.report)
    mesh = read_hex_mesh(args.hex_mesh)
    design = MappedDesign(
        surface=args.surface,
        kind=args.kind,
        cells_per_element=_cells_per_element(args.cells_per_element),
        terms=tuple(map(tuple, args.term)),
    )
    if args.grid is not None:
        raise ValueError("--grid is not used with --hex-mesh; give --voxel MM")
    voxel = args.voxel
    if voxel is None:
        voxel = _min_edge(mesh) / max(design.cells_per_element) / 25
    porosity = None
    if mesh.porosity is None:
        try:
            porosity = float(args.porosity)
        except (TypeError, ValueError):
            raise ValueError(
                f"with --hex-mesh, --porosity is one number (got {args.porosity!r}); per-element "
                "targets go in the mesh file's 'porosity' cell data"
            ) from None
    step, close = stage_progress(6, quiet=args.quiet)
    try:
        result = generate_mapped(
            mesh,
            design,
            voxel=voxel,
            porosity=porosity,
            device=args.device,
            keep_islands=args.keep_islands,
            mesher=args.mesher,
            progress=step,
        )
    finally:
        close()
    if not result.report["watertight"]:
        raise ValueError("the mesh is not watertight; nothing was written (try a finer --voxel)")
    out = export_mesh(result.mesh, args.output, ascii_stl=args.ascii)
    if args.report:
        write_json(args.report, result.report)
    if args.json:
        print(json.dumps(result.report, indent=2))
    elif not args.quiet:
        print(summary(result.report, out, args.report))
        print(hex_mesh_summary(result.report))
    return 0


# --- scaffold bionic -----------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("ct_input", metavar="CT_INPUT", help="CT volume: file, folder of slices or glob")
    p.add_argument(
        "--voxel-size",
        type=float,
        nargs="+",
        metavar="MM",
        help="CT voxel size in mm (one value or z y x); overrides the file's metadata",
    )
    s = p.add_argument_group("segmentation")
    s.add_argument(
        "--threshold",
        default="otsu",
        help="otsu (default), gradient, multi-otsu:K or a grey value",
    )
    s.add_argument("--smooth", type=float, default=0.0, metavar="SIGMA", help="Gaussian, voxels")
    s.add_argument("--invert", action="store_true", help="bone is the dark phase")
    m = p.add_argument_group("mesh and cells")
    m.add_argument(
        "--shape",
        choices=("auto", "box", "envelope"),
        default="auto",
        help="outer shape: the scan's box, or the bone's envelope (closed, filled mask); auto "
        "takes the box when bone reaches every face of the scan (a region cut from a bone)",
    )
    m.add_argument(
        "--elements",
        type=int,
        metavar="N",
        help="elements along the longest axis (default: element size = mean pore size of the "
        "bone / the cell's pore-to-cell ratio, so pore sizes match)",
    )
    m.add_argument(
        "--surface",
        default="gyroid",
        metavar="NAME",
        help=f"TPMS surface: {', '.join(s for s in SURFACE_NAMES if s != 'periodic')}",
    )
    m.add_argument("--kind", default="network", choices=KIND_NAMES)
    m.add_argument(
        "--window",
        type=float,
        metavar="MM",
        help="window of the local porosity and pore-size maps (default: 2 element sizes)",
    )
    m.add_argument(
        "--no-grading",
        action="store_true",
        help="keep the lattice regular (do not move inner nodes by the pore size)",
    )
    m.add_argument(
        "--voxel", type=float, metavar="MM", help="scaffold voxel (default: element size / 24)"
    )
    o = p.add_argument_group("output")
    o.add_argument("-o", "--output", required=True, metavar="FILE", help=".stl, .ply, .obj, .3mf")
    o.add_argument("--report", metavar="FILE.json", help="JSON report")
    o.add_argument("--figure", metavar="FILE.png", help="PNG: bone vs scaffold distributions")
    o.add_argument("--hex-mesh-out", metavar="FILE", help="write the hex mesh (.vtu, .msh, ...)")
    o.add_argument("--json", action="store_true", help="print the JSON report on stdout")
    o.add_argument("-q", "--quiet", action="store_true", help="no progress or summary")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")


def _number(value, fmt: str = ".3f") -> str:
    return "n/a" if value is None else format(value, fmt)


def bionic_summary(report: dict) -> str:
    b, s = report["bone"], report["scaffold"]
    lines = [
        f"bone      porosity {b['porosity']:.3f}, pore size mean {b['pore_size']['mean_mm']:.4g} mm"
        f" (d50 {b['pore_size']['d50_mm']:.4g}), shape {report['shape']}",
        f"mesh      {report['hex_mesh']['elements']} elements of ~{report['element_size_mm']:.4g}"
        f" mm, min scaled Jacobian {report['hex_mesh']['scaled_jacobian_min']:.2f}",
        f"scaffold  porosity voxel {s['porosity_voxel']:.3f} mesh {s['porosity_mesh']:.3f}, pore "
        f"size mean {s['pore_size']['mean_mm']:.4g} mm (d50 {s['pore_size']['d50_mm']:.4g})",
        f"elements  target vs achieved porosity: worst error {report['element_error_max']:.4f}, "
        f"correlation {_number(report['comparison']['element_porosity_correlation'])}",
        f"mesh      {s['triangles']:,} triangles, {s['bodies']} body, watertight: "
        f"{'yes' if s['watertight'] else 'NO'}",
    ]
    return "\n".join(lines)


def write_figure(path, result) -> Path:
    """PNG: bone vs scaffold pore-size histograms, and per-element target vs achieved porosity."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from scaffold.io.files import atomic_write

    rep = result.report
    fig, axes = plt.subplots(2, 2, figsize=(10, 8.5))
    (ax3, ax4), (ax1, ax2) = axes
    cmap = matplotlib.colors.ListedColormap(["white", "#9ecae1", "#3c3c3c"])  # outside, pore, solid
    for ax, sl, ext, title in (
        (ax3, result.bone_slice, result.bone_extent, "bone (segmented), middle z section"),
        (ax4, result.scaffold_slice, result.scaffold_extent, "scaffold, same section"),
    ):
        ax.imshow(
            sl + 1, cmap=cmap, vmin=0, vmax=2, origin="lower", extent=ext, interpolation="nearest"
        )
        ax.set_title(title)
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
    ax4.set_xlim(result.bone_extent[:2])
    ax4.set_ylim(result.bone_extent[2:])
    hi = float(max(result.bone_pore_sizes.max(), result.scaffold_pore_sizes.max()))
    bins = np.linspace(0, hi, 25)
    ax1.hist(result.bone_pore_sizes, bins=bins, density=True, alpha=0.6, label="bone")
    ax1.hist(result.scaffold_pore_sizes, bins=bins, density=True, alpha=0.6, label="scaffold")
    ax1.set_xlabel("local pore size (diameter) [mm]")
    ax1.set_ylabel("volume density [1/mm]")
    ax1.set_title("pore size: bone vs scaffold")
    ax1.legend()
    tgt = np.array([e["target"] for e in rep["elements"]])
    got = np.array([np.nan if e["achieved"] is None else e["achieved"] for e in rep["elements"]])
    lo = float(np.nanmin([tgt.min(), np.nanmin(got)])) - 0.02
    hi2 = float(np.nanmax([tgt.max(), np.nanmax(got)])) + 0.02
    ax2.plot([lo, hi2], [lo, hi2], color="0.6", lw=1)
    ax2.scatter(tgt, got, s=12)
    ax2.set_xlabel("element target porosity (bone, local)")
    ax2.set_ylabel("achieved porosity (scaffold, voxel)")
    ax2.set_title(f"{len(tgt)} elements, worst error {rep['element_error_max']:.3f}")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    with atomic_write(path, "wb") as fh:
        fh.write(buf.getvalue())
    return Path(path)


def run(args) -> int:
    from scaffold.cli.common import check_output_paths, stage_progress
    from scaffold.io.files import write_json
    from scaffold.io.images import load_volume
    from scaffold.io.mesh import export_mesh, exporter_for
    from scaffold.mapping.bionic import bionic_scaffold

    exporter_for(args.output)
    check_output_paths(args.output, args.report, args.figure, args.hex_mesh_out)
    if args.figure and Path(args.figure).suffix.lower() != ".png":
        raise ValueError(f"--figure must be a .png file, got {args.figure}")
    vs = args.voxel_size
    if vs is not None and len(vs) not in (1, 3):
        raise ValueError(f"--voxel-size takes one value or three (z y x), got {len(vs)}")
    volume = load_volume(
        args.ct_input, voxel_size=None if vs is None else tuple(vs) * (3 // len(vs))
    )
    step, close = stage_progress(8, quiet=args.quiet)
    try:
        result = bionic_scaffold(
            volume,
            threshold=args.threshold,
            smooth_sigma=args.smooth,
            invert=args.invert,
            shape=args.shape,
            elements=args.elements,
            surface=args.surface,
            kind=args.kind,
            window_mm=args.window,
            grading=not args.no_grading,
            voxel=args.voxel,
            device=args.device,
            progress=step,
        )
    finally:
        close()
    report = result.report
    if not report["scaffold"]["watertight"]:
        raise ValueError(
            "the scaffold is not watertight; nothing was written (try a finer --voxel)"
        )
    out = export_mesh(result.mesh, args.output)
    if args.hex_mesh_out:
        from scaffold.io.hexmesh import write_hex_mesh

        achieved = [
            e["achieved"] if e["achieved"] is not None else float("nan") for e in report["elements"]
        ]
        write_hex_mesh(args.hex_mesh_out, result.hex_mesh, cell_data={"achieved": achieved})
    if args.figure:
        write_figure(args.figure, result)
    if args.report:
        write_json(args.report, report)
    if args.json:
        print(json.dumps(report, indent=2))
    elif not args.quiet:
        print(bionic_summary(report))
        files = [str(out)] + [f for f in (args.report, args.figure, args.hex_mesh_out) if f]
        print(f"wrote     {', '.join(files)}", file=sys.stdout)
    return 0
