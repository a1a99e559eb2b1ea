"""``scaffold toolpath``: CT image (or porosity map) -> bi-layer zigzag G-code, STL-free.

Ahsan, Xie & Khoda: each layer's outline (and holes) comes from its slice; strand spacing follows
the image's quantised grey-value profiles through fitted Bezier curves (Algorithm 1), a grey ->
porosity mapping, eq. (3) and Algorithm 2; the design's cell porosity (eq. 4) is compared with the
image's porosity map, and with a uniform design at the same mean (the paper's Table 1).
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np

from scaffold.printer.gcode import GCODE_SUFFIXES


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "input",
        help="CT image (anything `scaffold analyze` reads: TIFF, DICOM, NRRD, PNG series, "
        ".npy/.npz) or a porosity map .npz (with a 'porosity' array)",
    )
    m = p.add_argument_group("machine")
    m.add_argument(
        "--printer",
        default="marlin-pneumatic",
        metavar="PROFILE",
        help="built-in profile name or a .toml file (default marlin-pneumatic)",
    )
    m.add_argument(
        "--nozzle", type=float, required=True, metavar="MM", help="strand diameter D, mm"
    )
    m.add_argument(
        "--at",
        type=float,
        nargs=2,
        metavar=("X", "Y"),
        help="bed position of the part's centre, mm (default the bed's centre)",
    )
    d = p.add_argument_group("design")
    d.add_argument("--layers", type=int, help="layer count (default: the stack's height / layer)")
    d.add_argument("--layer-height", type=float, metavar="MM", help="default: the nozzle D")
    d.add_argument(
        "--theta", type=float, default=90.0, metavar="DEG", help="angle between layers (90)"
    )
    d.add_argument(
        "--walk", type=float, default=0.0, metavar="DEG", help="first layer's walk direction (0=X)"
    )
    d.add_argument(
        "--porosity-range",
        type=float,
        nargs=2,
        metavar=("BONE", "PORE"),
        help="porosity of the top grey level (bone) and of level 0 (pore), linear between; "
        "default: fitted to the image's porosity map by least squares",
    )
    d.add_argument(
        "--spacing",
        choices=("fit", "paper", "uniform"),
        default="fit",
        help="strand gaps: fit = chosen to minimise the design's porosity error against the "
        "image (default; never worse than uniform), paper = Algorithm 2 as published, uniform "
        "= one gap for the image's mean porosity",
    )
    d.add_argument(
        "--max-gap",
        type=float,
        metavar="MM",
        help="largest printable gap of the fitted design (default: eq. 3 at porosity 0.95)",
    )
    d.add_argument(
        "--max-gap-change",
        type=float,
        metavar="MM",
        help="largest change between neighbouring gaps of the fitted design (default: free)",
    )
    d.add_argument(
        "--compare-cells",
        type=int,
        default=0,
        metavar="K",
        help="also report the mean %% error of K random cells per design (the paper's Table 1)",
    )
    d.add_argument("--seed", type=int, default=0, help="seed of --compare-cells (default 0)")
    d.add_argument("--levels", type=int, default=8, help="quantisation levels l (default 8)")
    d.add_argument("--bezier-points", type=int, default=4, help="Algorithm 1 segment size s (4)")
    d.add_argument(
        "--bezier-mse", type=float, default=0.05, help="Algorithm 1 error threshold E_thr (0.05)"
    )
    d.add_argument(
        "--profile-scope",
        choices=("part", "image"),
        default="part",
        help="column/row means over the part's pixels (default) or the whole slice (paper)",
    )
    d.add_argument(
        "--on-overlap",
        choices=("clamp", "raise"),
        default="clamp",
        help="porosity below the reachable minimum: clamp with a warning (default) or refuse",
    )
    d.add_argument(
        "--window",
        type=float,
        metavar="MM",
        help="window of the image's porosity map at print scale (default 8 D, >= 3 pixels)",
    )
    i = p.add_argument_group("image")
    i.add_argument(
        "--threshold",
        default="auto",
        help="auto (200 HU for CT in Hounsfield units, else otsu), otsu, gradient, "
        "multi-otsu:K or a grey value",
    )
    i.add_argument("--invert", action="store_true", help="bone is the dark phase")
    i.add_argument("--smooth", type=float, default=0.0, metavar="SIGMA", help="voxels, before")
    i.add_argument("--voxel-size", type=float, nargs="+", metavar="MM", help="1 or 3 (z y x)")
    i.add_argument("--scale", type=float, default=1.0, help="print scale factor (default 1)")
    o = p.add_argument_group("outline (mm at print scale)")
    o.add_argument("--close", type=float, metavar="MM", help="closing radius (default 8 D)")
    o.add_argument("--min-hole", type=float, metavar="MM2", help="smaller holes are filled")
    o.add_argument("--min-area", type=float, metavar="MM2", help="smaller islands are dropped")
    o.add_argument("--simplify", type=float, metavar="MM", help="tolerance (default D / 4)")
    o.add_argument(
        "--smooth-outline",
        type=float,
        metavar="MM",
        help="Gaussian sigma before tracing (default one pixel: no pixel staircase)",
    )
    w = p.add_argument_group("output")
    w.add_argument("-o", "--output", required=True, metavar="FILE.gcode")
    w.add_argument("--plan", metavar="FILE.json", help="hierarchical JSON toolpath (for verify)")
    w.add_argument("--report", metavar="FILE.json", help="JSON report")
    w.add_argument("--json", action="store_true", help="print the report on stdout")
    w.add_argument("--preview", metavar="DIR", help="PNG previews (created if missing)")
    w.add_argument("-q", "--quiet", action="store_true", help="no progress or summary")


GC_THRESHOLD = (100_000, 50, 100)
"""The cyclic collector's thresholds while the command runs (Python's are ``(700, 10, 10)``).

A 100-layer plan allocates millions of small lists (strand ends, ring arcs, the JSON plan's
points) and almost no reference cycles; with the default thresholds the collector's full
passes over them cost about 0.7 s of a run. The command's own process only: the thresholds are
restored when it returns, and the library functions leave the collector alone.
"""


def run(args) -> int:
    old = gc.get_threshold()
    gc.set_threshold(*GC_THRESHOLD)
    try:
        return _run(args)
    finally:
        gc.set_threshold(*old)


def _run(args) -> int:
    from scaffold.api.functions import toolpath
    from scaffold.cli.common import check_output_paths, stage_progress

    t0 = time.perf_counter()
    if not str(args.output).lower().endswith(GCODE_SUFFIXES):
        raise ValueError(f"-o {args.output}: write G-code to a .gcode file")
    check_output_paths(args.output, args.report, args.plan)
    if args.preview:
        folder = Path(args.preview)
        if not folder.resolve().parent.is_dir():
            raise ValueError(f"cannot write previews in {folder}: its parent does not exist")
    step, close = stage_progress(4, quiet=args.quiet)
    try:
        program = toolpath(
            args.input,
            nozzle=args.nozzle,
            printer=args.printer,
            at=args.at,
            layers=args.layers,
            layer_height=args.layer_height,
            theta=args.theta,
            walk=args.walk,
            porosity_range=args.porosity_range,
            spacing=args.spacing,
            max_gap=args.max_gap,
            max_gap_change=args.max_gap_change,
            compare_cells=args.compare_cells,
            seed=args.seed,
            levels=args.levels,
            bezier_points=args.bezier_points,
            bezier_mse=args.bezier_mse,
            profile_scope=args.profile_scope,
            on_overlap=args.on_overlap,
            window=args.window,
            threshold=args.threshold,
            invert=args.invert,
            smooth=args.smooth,
            voxel_size=args.voxel_size,
            scale=args.scale,
            close=args.close,
            min_hole=args.min_hole,
            min_area=args.min_area,
            simplify=args.simplify,
            smooth_outline=args.smooth_outline,
            progress=step,
        )
        out = program.save(args.output)
        if args.plan:
            program.save(args.plan)
        previews = []
        if args.preview:
            step("previews")
            previews = program.save_previews(args.preview)
    finally:
        close()
    report = dict(program.report)
    report.pop("time_s")
    report.update(
        output=str(out),
        plan=args.plan,
        previews=[str(p) for p in previews],
        time_s=time.perf_counter() - t0,
    )
    if args.report:
        from scaffold.io.files import write_json

        write_json(args.report, report)
    if args.json:
        print(json.dumps(report, indent=2))
    elif not args.quiet:
        tp = program.toolpath
        d, dm = report["nozzle_mm"], report["porosity_design"]
        (xmin, xmax), (ymin, ymax), (zmin, zmax) = (report["bounds_mm"][a] for a in "xyz")
        spc = np.concatenate([layer.spacings_mm for layer in tp.layers])
        print(
            f"{len(tp.layers)} layers, {tp.path_count} paths, strands D {d:g} mm spaced "
            f"{spc.min():.3f}-{spc.max():.3f} mm, theta {tp.theta_deg:g} deg on "
            f"{report['printer']}\n"
            f"porosity  design {dm['mean']:.3f} ({dm['min']:.3f}-{dm['max']:.3f}), image "
            f"{report['porosity_image_mean']:.3f}; error vs image "
            f"{report['porosity_error_proposed']:.1f} % ({args.spacing}; fit "
            f"{report['porosity_error_fit']:.1f} %, paper {report['porosity_error_paper']:.1f} %,"
            f" uniform {report['porosity_error_uniform']:.1f} %)\n"
            f"material  {tp.material_volume_mm3:.1f} mm^3, about "
            f"{report['estimated_time_s'] / 60:.1f} min, within X {xmin:.1f}..{xmax:.1f} "
            f"Y {ymin:.1f}..{ymax:.1f} Z {zmin:.2f}..{zmax:.2f} mm\n"
            f"wrote     {out}"
            + (f", {args.plan}" if args.plan else "")
            + (f", {args.report}" if args.report else "")
            + (f", {len(previews)} previews in {args.preview}" if previews else ""),
            file=sys.stdout,
        )
    return 0
