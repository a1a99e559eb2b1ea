"""``scaffold analyze``: CT image -> segmentation, morphometry, texture, profiles, porosity map."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from scaffold.cli.common import check_output_paths


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "input",
        metavar="INPUT",
        help="TIFF (multi-page), folder or glob of TIFF/PNG/BMP/JPEG/DICOM slices, DICOM file, "
        "NRRD, .npy or .npz",
    )
    p.add_argument(
        "--voxel-size",
        type=float,
        nargs="+",
        metavar="MM",
        help="voxel size in mm, one value or z y x (overrides the file's metadata)",
    )
    r = p.add_argument_group("region of interest").add_mutually_exclusive_group()
    r.add_argument("--roi", metavar="MASK", help="mask image of the same shape (nonzero = analyse)")
    r.add_argument(
        "--roi-box",
        type=int,
        nargs=6,
        metavar=("Z0", "Z1", "Y0", "Y1", "X0", "X1"),
        help="voxel index box, half-open",
    )
    s = p.add_argument_group("segmentation")
    s.add_argument(
        "--threshold",
        default="otsu",
        help="otsu (default), gradient (Shi et al.: boundary at the gradient maximum), "
        "multi-otsu:K, or a grey value",
    )
    s.add_argument(
        "--smooth",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="Gaussian smoothing before thresholding, voxels (default 0)",
    )
    s.add_argument("--invert", action="store_true", help="bone is dark")
    m = p.add_argument_group("measures")
    m.add_argument(
        "--no-thickness",
        action="store_true",
        help="skip local thickness (Tb.Th, Tb.Sp, pore sizes)",
    )
    m.add_argument(
        "--glcm-levels",
        type=int,
        default=8,
        metavar="N",
        help="grey levels for the GLCM (default 8)",
    )
    m.add_argument(
        "--glcm-distances",
        type=int,
        nargs="+",
        default=[1],
        metavar="D",
        help="GLCM pixel distances (default 1)",
    )
    m.add_argument(
        "--glcm-angles",
        type=float,
        nargs="+",
        default=[0.0, 45.0, 90.0, 135.0],
        metavar="DEG",
        help="GLCM angles in degrees (default 0 45 90 135)",
    )
    m.add_argument(
        "--quantize-levels",
        type=int,
        default=8,
        metavar="L",
        help="quantisation levels l for the profiles (Ahsan et al.: 8)",
    )
    m.add_argument(
        "--bezier-points",
        type=int,
        default=4,
        metavar="S",
        help="initial points s of a Bezier segment (default 4)",
    )
    m.add_argument(
        "--bezier-mse",
        type=float,
        default=0.01,
        metavar="E",
        help="error threshold E_thr of the Bezier fit, level^2 (default 0.01)",
    )
    m.add_argument(
        "--slice",
        type=int,
        metavar="K",
        help="slice shown in figures and profiled (default: middle)",
    )
    o = p.add_argument_group("output")
    o.add_argument("--report", metavar="FILE.json", help="write the JSON report here")
    o.add_argument("--json", action="store_true", help="print the JSON report on stdout")
    o.add_argument("--figures", metavar="DIR", help="write PNG figures into this folder")
    o.add_argument(
        "--porosity-map",
        metavar="OUT.npz",
        help="write the moving-window porosity map (needs --window)",
    )
    o.add_argument(
        "--map-stride",
        type=int,
        default=1,
        metavar="N",
        help="keep every N-th voxel of the porosity map along each axis (default 1)",
    )
    o.add_argument(
        "--window",
        type=float,
        nargs="+",
        metavar="MM",
        help="porosity-map window edge in mm, one value or z y x",
    )
    b = p.add_argument_group("big scans")
    b.add_argument(
        "--max-memory",
        type=float,
        metavar="GB",
        help="working memory for one brick; the scan is analysed in z-bricks that fit, with "
        "the whole volume's answers (default a quarter of the available memory)",
    )
    b.add_argument(
        "--brick-slices",
        type=int,
        metavar="N",
        help="bricks of N core slices whatever the budget (tuning; the answers do not change)",
    )
    b.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the bricks on a Dask cluster: tcp://host:port, or local[:N] for a local "
        "cluster of N workers (the 'dask' extra)",
    )
    p.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress or summary")


def _fmt(value, scale=1.0, unit="", digits=4):
    if value is None:
        return "n/a"
    return f"{value * scale:.{digits}g}{unit}"


def summary(report: dict, written: list[str]) -> str:
    """A short human summary of an analyze report."""
    inp, seg = report["input"], report["segmentation"]
    vox = " x ".join(f"{v * 1000:.4g}" for v in inp["voxel_size_mm"])
    shape = " x ".join(str(n) for n in inp["shape_zyx"])
    lines = [
        f"{inp['source']}: {shape} voxels (z y x), voxel {vox} um, {inp['dimensions']}-D",
        f"segment   {seg['method']} threshold {seg['threshold']:.5g}, bone {seg['bone_is']}",
        f"BV/TV     {report['bv_tv']:.4f}   porosity {report['porosity']:.4f}"
        f"   MTPT {_fmt(report['mtpt_mm']['mean'], 1000, ' um')}"
        f"   TN {report['tn']['mean']:.1f} regions/slice",
    ]
    if inp["dimensions"] == 3:
        if "tb_th_mm" in report:
            lines.append(
                f"Tb.Th     {_fmt(report['tb_th_mm'], 1000, ' um')}   "
                f"Tb.Sp {_fmt(report['tb_sp_mm'], 1000, ' um')}   "
                f"Tb.N {_fmt(report['tb_n_per_mm'], 1, ' /mm')}"
            )
        lines.append(
            f"BS/BV     {_fmt(report['bs_bv_per_mm'], 1, ' /mm')}   "
            f"Euler {report['euler_number']} (26-conn.)   "
            f"Conn.D {_fmt(report['conn_d_per_mm3'], 1, ' /mm^3')}   "
            f"DA {_fmt(report.get('da'), 1, '', 3)}"
        )
        pc = report["pore_interconnectivity"]
        lines.append(
            f"pores     {pc['interconnectivity'] * 100:.1f}% connected to the outside, "
            f"{pc['closed_pores']} closed"
            + (
                f", size d50 {report['pore_size_mm']['d50_mm'] * 1000:.4g} um"
                if "pore_size_mm" in report
                else ""
            )
        )
    g = report["glcm"]
    lines.append(
        f"GLCM      contrast {_fmt(g['contrast'])}  entropy {_fmt(g['entropy'])} bits  "
        f"energy(ASM) {_fmt(g['energy'])}  correlation {_fmt(g['correlation'])}"
    )
    pr = report["profiles"]
    lines.append(
        f"profiles  slice {pr['slice']}, l = {pr['quantize_levels']}: "
        f"{len(pr['fit_x']['segments'])} Bezier segments along x, "
        f"{len(pr['fit_y']['segments'])} along y"
    )
    if "bricks" in report:
        plan = report["brick_plan"]
        lines.append(
            f"bricks    {report['bricks']} of {plan['slices_per_brick']} slices within "
            f"{plan['max_memory_gb']:.3g} GB ({plan['scheduler']})"
        )
    if report["skipped"]:
        lines.append(f"skipped   {', '.join(report['skipped'])} (reasons in the report)")
    if written:
        lines.append(f"wrote     {', '.join(written)}")
    return "\n".join(lines)


def _print_plan(plan: dict) -> None:
    """The brick plan, on stderr (a terminal, beside the progress bars), before any brick is
    read."""
    print(
        f"plan: {plan['bricks']} brick(s) of {plan['slices_per_brick']} slices "
        f"(+{plan['halo_slices']} halo) within {plan['max_memory_gb']:.3g} GB for a "
        f"{plan['volume_gb']:.3g} GB scan; local thickness adds the halo its spheres need",
        file=sys.stderr,
    )


def run(args) -> int:
    from scaffold.api.functions import analyze
    from scaffold.imaging.volume import LazyVolume
    from scaffold.io.files import write_json
    from scaffold.io.images import load_volume

    def open_volume(path, voxel_size=None):  # until the lazy readers land
        return LazyVolume.from_volume(load_volume(path, voxel_size=voxel_size))

    if (args.porosity_map is None) != (args.window is None):
        raise ValueError("--porosity-map and --window go together (the map needs a window size)")
    if args.porosity_map is not None and Path(args.porosity_map).suffix.lower() != ".npz":
        raise ValueError(f"--porosity-map writes a .npz file, got {args.porosity_map!r}")
    for name, value in (("--voxel-size", args.voxel_size), ("--window", args.window)):
        if value is not None and len(value) not in (1, 3):
            raise ValueError(f"{name} takes one value or three (z y x), got {len(value)}")
    check_output_paths(args.report, args.porosity_map)
    if args.figures is not None and not Path(args.figures).is_dir():
        check_output_paths(args.figures)  # its parent must exist; the folder is created
    voxel = None
    if args.voxel_size is not None:
        voxel = args.voxel_size[0] if len(args.voxel_size) == 1 else tuple(args.voxel_size)
    if args.max_memory is not None and not args.max_memory > 0:
        raise ValueError(f"--max-memory must be a positive number of GB, got {args.max_memory:g}")
    if args.brick_slices is not None and args.brick_slices < 1:
        raise ValueError(f"--brick-slices must be at least 1 slice, got {args.brick_slices}")
    volume = open_volume(args.input, voxel_size=voxel)
    roi = None
    if args.roi is not None and args.roi_box is None:
        roi = open_volume(args.roi, voxel_size=volume.voxel_size_mm)
    from scaffold.cli.tiled import _client

    client, cluster = _client(args.scheduler)
    from scaffold.api.progress import CountBar

    # a bar per stage (bricks done, rate, ETA) on stderr, only on a terminal
    bars = CountBar(unit="brick", enabled=not args.quiet and sys.stderr.isatty())
    try:
        result = analyze(
            volume,
            threshold=args.threshold,
            smooth=args.smooth,
            invert=args.invert,
            roi=roi,
            roi_box=args.roi_box,
            window=None
            if args.window is None
            else (args.window[0] if len(args.window) == 1 else tuple(args.window)),
            map_stride=args.map_stride,
            thickness=not args.no_thickness,
            glcm_levels=args.glcm_levels,
            glcm_distances=tuple(args.glcm_distances),
            glcm_angles=tuple(args.glcm_angles),
            quantize_levels=args.quantize_levels,
            bezier_points=args.bezier_points,
            bezier_mse=args.bezier_mse,
            slice_index=args.slice,
            max_memory_gb=args.max_memory,
            brick_slices=args.brick_slices,
            client=client,
            on_plan=_print_plan if not args.quiet and sys.stderr.isatty() else None,
            device=args.device,
            progress=bars,
        )
    finally:
        bars.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    report = result.report
    written = []
    if args.porosity_map is not None:
        from scaffold.io.maps import save_porosity_map

        save_porosity_map(
            args.porosity_map, result.result.porosity_map, slices=result.result.porosity_slices
        )
        report["porosity_map"]["path"] = str(args.porosity_map)
        written.append(str(args.porosity_map))
    if args.figures is not None:
        files = result.save_figures(args.figures)
        report["figures"] = [str(f) for f in files]
        written.append(f"{len(files)} figures in {args.figures}")
    if args.report:
        write_json(args.report, report)
        written.append(str(args.report))
    if args.json:
        print(json.dumps(report, indent=2))
    elif not args.quiet:
        print(summary(report, written))
    sys.stdout.flush()
    return 0
