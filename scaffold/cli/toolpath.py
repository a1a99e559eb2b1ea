"""``scaffold toolpath``: CT image (or porosity map) -> bi-layer zigzag G-code, STL-free.

Ahsan, Xie & Khoda: each layer's outline (and holes) comes from its slice; strand spacing follows
the image's quantised grey-value profiles through fitted Bezier curves (Algorithm 1), a grey ->
porosity mapping, eq. (3) and Algorithm 2; the design's cell porosity (eq. 4) is compared with the
image's porosity map, and with a uniform design at the same mean (the paper's Table 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

BONE_HU = 200.0
"""Default bone threshold for CT in Hounsfield units (trabecular and cortical bone lie above)."""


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


def _positive(name: str, v, *, allow_none=True):
    if v is None and allow_none:
        return
    if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive number, got {v!r}")


def _is_porosity_map(path: Path) -> bool:
    if path.suffix.lower() != ".npz" or not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as npz:
            return "porosity" in npz.files
    except (OSError, ValueError):
        return False


def _inputs(args, options, d: float):
    """(values, masks, image porosity, voxel (z,y,x), info) for the chosen layer slices."""
    from scaffold.printer.contours import clean_mask

    path = Path(args.input)
    vox_override = None
    if args.voxel_size:
        if len(args.voxel_size) not in (1, 3):
            raise ValueError(f"--voxel-size takes 1 or 3 values, got {len(args.voxel_size)}")
        vox_override = args.voxel_size[0] if len(args.voxel_size) == 1 else args.voxel_size
    info = {"input": str(path)}
    if _is_porosity_map(path):
        from scaffold.io.maps import load_porosity_map

        pmap = load_porosity_map(path, voxel_size=vox_override)
        data = pmap.porosity.astype(np.float64)
        vox = pmap.voxel_size_mm
        info["input_kind"] = "porosity map"
        if not np.all(np.isnan(data) | ((data >= 0) & (data < 1))):
            raise ValueError(f"{path}: porosity map values must lie in [0, 1) (NaN outside)")
        seg_mask = np.isfinite(data)
        pore = data
        grey = None
    else:
        from scaffold.io.images import open_volume

        vol = open_volume(path, voxel_size=vox_override)  # read lazily: only the layers' slices
        threshold = _threshold(args.threshold)
        if threshold == "auto":
            threshold = BONE_HU if vol.meta.get("units") == "HU" else "otsu"
        vox = vol.voxel_size_mm
        pore = None
    nz = vol.shape[0] if pore is None else seg_mask.shape[0]
    h = args.layer_height if args.layer_height is not None else d
    n = args.layers
    if n is None:
        n = 2 if nz == 1 else max(2, int(round(nz * vox[0] * args.scale / h)))
    if n < 1:
        raise ValueError(f"--layers must be at least 1, got {n}")
    idx = np.minimum(nz - 1, ((np.arange(n) + 0.5) * nz / n).astype(int))
    info["slices"] = idx.tolist()
    info["slice_mapping"] = (
        f"layer i of {n} takes slice floor((i + 0.5) * {nz} / {n}) of the {nz}-slice stack "
        "(the slice at its height; a bi-layer is compared with the mean of its two slices)"
        if nz > 1
        else "every layer takes the single slice"
    )
    if pore is None:
        from scaffold.imaging.analysis import segment_slices

        seg = segment_slices(
            vol, idx, threshold=threshold, smooth_sigma=args.smooth, invert=args.invert
        )
        info.update(
            input_kind="image",
            units=vol.meta.get("units", ""),
            threshold=float(seg.threshold),
            threshold_method=seg.method,
            bone_fraction=float(seg.bone_fraction),
        )
        masks = seg.masks
        grey = seg.grey  # the file's dtype: 8- and 16-bit scans quantise by table
    else:
        masks = seg_mask[idx]
    pixel = (vox[1] * args.scale, vox[2] * args.scale)
    if grey is not None:
        # the part: the bone mask closed and filled at the printer's scale
        regions = np.stack([clean_mask(m, pixel_mm=pixel, options=options) for m in masks])
        if not regions.any():
            raise ValueError("the segmentation leaves no part to print (try --threshold)")
        from scaffold.imaging.porosity_map import porosity_map
        from scaffold.imaging.profiles import quantize

        values = quantize(grey, args.levels, mask=regions).astype(np.float64)
        window = args.window if args.window is not None else 8 * d
        window = max(window, 3 * max(pixel))
        pm = porosity_map(
            masks, (vox[0], vox[1], vox[2]), window_mm=window / args.scale, roi=regions, planar=True
        )
        image_porosity = pm.porosity.astype(np.float64)
        info["window_mm"] = window
        part_masks = regions
    else:
        values = pore[idx]
        image_porosity = pore[idx]
        part_masks = np.stack([clean_mask(m, pixel_mm=pixel, options=options) for m in masks])
        if not part_masks.any():
            raise ValueError("the porosity map leaves no part to print (all NaN?)")
        info["window_mm"] = None
    return values, part_masks, image_porosity, vox, pixel, info


def _threshold(text: str):
    try:
        return float(text)
    except ValueError:
        return text


def run(args) -> int:
    from scaffold.cli.generate import check_output_paths, stage_progress
    from scaffold.io.toolpath import write_gcode, write_previews, write_toolpath_json
    from scaffold.printer.contours import OutlineOptions
    from scaffold.printer.gcode import to_gcode
    from scaffold.printer.profiles import load_profile
    from scaffold.printer.spacing import GreyToPorosity, min_porosity
    from scaffold.printer.toolpath import design_from_slices

    t0 = time.perf_counter()
    profile = load_profile(args.printer)
    d = args.nozzle
    _positive("--nozzle", d, allow_none=False)
    _positive("--scale", args.scale, allow_none=False)
    _positive("--layer-height", args.layer_height)
    _positive("--window", args.window)
    _positive("--max-gap", args.max_gap)
    if args.max_gap is not None and args.max_gap < d:
        raise ValueError(f"--max-gap {args.max_gap:g} mm is below the strand diameter {d:g} mm")
    if args.max_gap_change is not None and not (
        math.isfinite(args.max_gap_change) and args.max_gap_change >= 0
    ):
        raise ValueError(f"--max-gap-change must be a number of mm >= 0, got {args.max_gap_change}")
    if args.compare_cells < 0:
        raise ValueError(f"--compare-cells must be 0 or more cells, got {args.compare_cells}")
    if args.layers is not None and args.layers < 1:
        raise ValueError(f"--layers must be at least 1, got {args.layers}")
    if not str(args.output).lower().endswith((".gcode", ".gco", ".nc", ".g")):
        raise ValueError(f"-o {args.output}: write G-code to a .gcode file")
    check_output_paths(args.output, args.report, args.plan)
    if args.preview:
        folder = Path(args.preview)
        if not folder.resolve().parent.is_dir():
            raise ValueError(f"cannot write previews in {folder}: its parent does not exist")
    mapping = "fit"
    if args.porosity_range is not None:
        lo, hi = args.porosity_range
        mapping = GreyToPorosity(levels=args.levels, porosity_min=lo, porosity_max=hi)
    options = OutlineOptions(
        close_mm=8 * d if args.close is None else args.close,
        min_hole_mm2=(10 * d) ** 2 if args.min_hole is None else args.min_hole,
        min_area_mm2=(4 * d) ** 2 if args.min_area is None else args.min_area,
        simplify_mm=d / 4 if args.simplify is None else args.simplify,
        smooth_mm=0.0 if args.smooth_outline is None else args.smooth_outline,
    )
    step, close = stage_progress(4, quiet=args.quiet)
    try:
        step("reading and segmenting")
        values, masks, image_porosity, vox, pixel, info = _inputs(args, options, d)
        if args.smooth_outline is None:
            options = dataclasses.replace(options, smooth_mm=max(pixel))
        porous_map_input = info["input_kind"] == "porosity map"
        floor = min_porosity(theta=args.theta)

        def identity(p):
            return np.clip(np.asarray(p, dtype=np.float64), 0.0, 0.999)

        to_porosity = identity if porous_map_input else mapping
        # place the part: centre of its outlines' bounding box (all layers) at --at / bed centre
        import shapely

        from scaffold.printer.contours import slice_outline

        # the masks are cleaned already (with these options): trace them as they are
        traced = [slice_outline(m, pixel_mm=pixel, options=options, cleaned=True) for m in masks]
        if all(o.is_empty for o in traced):
            raise ValueError("nothing to print: no outline is left after cleaning the slices")
        bx0, by0, bx1, by1 = shapely.union_all([o for o in traced if not o.is_empty]).bounds
        cx, cy = 0.5 * (bx0 + bx1), 0.5 * (by0 + by1)
        at = args.at or (
            0.5 * (profile.bed_x[0] + profile.bed_x[1]),
            0.5 * (profile.bed_y[0] + profile.bed_y[1]),
        )
        origin = (at[1] - cy, at[0] - cx)
        outlines = [shapely.affinity.translate(o, xoff=origin[1], yoff=origin[0]) for o in traced]
        step("planning strands")
        design = design_from_slices(
            values,
            masks,
            image_porosity,
            pixel_mm=pixel,
            origin_mm=origin,
            to_porosity=to_porosity,
            levels=args.levels,
            diameter=d,
            theta=args.theta,
            layer_height=args.layer_height,
            first_walk_deg=args.walk,
            z0=profile.bed_z[0],
            outline_options=options,
            outlines=outlines,
            profile_scope=args.profile_scope,
            bezier_points=args.bezier_points,
            bezier_mse=args.bezier_mse,
            on_overlap=args.on_overlap,
            spacing=args.spacing,
            max_gap=args.max_gap,
            max_gap_change=args.max_gap_change,
            compare_cells=args.compare_cells,
            seed=args.seed,
        )
        tp = design.toolpath
        step("writing G-code")
        dm = design.design_maps[np.isfinite(design.design_maps)]
        im = design.image_maps[np.isfinite(design.image_maps)]
        meta = {
            "input": Path(args.input).name,
            "scale": f"{args.scale:g}",
            "porosity_design_min": f"{dm.min():.4f}",
            "porosity_design_mean": f"{dm.mean():.4f}",
            "porosity_design_max": f"{dm.max():.4f}",
            "porosity_image_mean": f"{im.mean():.4f}",
            "spacing": args.spacing,
            "porosity_error_proposed_pct": f"{design.porosity_error_proposed:.2f}",
            "porosity_error_fit_pct": f"{design.porosity_error_fit:.2f}",
            "porosity_error_paper_pct": f"{design.porosity_error_paper:.2f}",
            "porosity_error_uniform_pct": f"{design.porosity_error_uniform:.2f}",
            "mapping": (
                "porosity map (identity)"
                if porous_map_input
                else f"grey level 0 -> {design.mapping.porosity_max:.4f}, level "
                f"{args.levels - 1} -> {design.mapping.porosity_min:.4f}, linear"
                + (" (fitted to the image)" if mapping == "fit" else "")
                + (
                    f"; bound active: {'; '.join(design.mapping_bounds)}"
                    if design.mapping_bounds
                    else ""
                )
            ),
        }
        text = to_gcode(tp, profile, metadata=meta)
        from scaffold.printer.gcode import read_header

        head = read_header(text)
        out = write_gcode(args.output, text)
        if args.plan:
            write_toolpath_json(args.plan, tp, meta={**meta, "profile": profile.name})
        previews = []
        if args.preview:
            step("previews")
            folder = Path(args.preview)
            folder.mkdir(exist_ok=True)
            ny, nx = design.design_maps.shape[1:]
            extent = (
                origin[1] - 0.5 * pixel[1],
                origin[1] + (nx - 0.5) * pixel[1],
                origin[0] - 0.5 * pixel[0],
                origin[0] + (ny - 0.5) * pixel[0],
            )
            previews = write_previews(
                folder,
                tp,
                design_map=design.design_maps[0],
                image_map=design.image_maps[0],
                extent=extent,
                comparison={
                    f"{m} ({err:.1f} %)": design.comparison_maps[m]
                    for m, err in (
                        ("fit", design.porosity_error_fit),
                        ("paper", design.porosity_error_paper),
                        ("uniform", design.porosity_error_uniform),
                    )
                },
            )
    finally:
        close()
    xmin, xmax, ymin, ymax, zmin, zmax = tp.bounds()
    report = {
        "input": info,
        "printer": profile.name,
        "nozzle_mm": d,
        "layer_height_mm": tp.layer_height_mm,
        "theta_deg": tp.theta_deg,
        "scale": args.scale,
        "pixel_mm": list(pixel),
        "layers": len(tp.layers),
        "paths": tp.path_count,
        "paths_per_layer": [len(layer.paths) for layer in tp.layers],
        "spacing_mm": [np.round(layer.spacings_mm, 5).tolist() for layer in tp.layers],
        "spacing": args.spacing,
        "porosity_error_proposed": design.porosity_error_proposed,
        "porosity_error_fit": design.porosity_error_fit,
        "porosity_error_paper": design.porosity_error_paper,
        "porosity_error_uniform": design.porosity_error_uniform,
        "fit_choice": list(design.fit_choice),
        "max_gap_mm": design.max_gap_mm,
        "max_gap_change_mm": design.max_gap_change_mm,
        "compare_cells": design.compare_cells,
        "uniform_porosity": design.uniform_porosity,
        "compared_pixels": design.compared_pixels,
        "porosity_design": {
            "min": float(dm.min()),
            "mean": float(dm.mean()),
            "max": float(dm.max()),
        },
        "porosity_image_mean": float(im.mean()),
        "porosity_reachable_min": floor,
        "mapping": meta["mapping"],
        "mapping_bounds_active": list(design.mapping_bounds),
        "bezier_segments": [[len(fx.segments), len(fy.segments)] for fx, fy in design.fits],
        "deposited_length_mm": tp.deposited_length_mm,
        "material_volume_mm3": tp.material_volume_mm3,
        "estimated_time_s": float(head["estimated_time_s"]),
        "bounds_mm": {"x": [xmin, xmax], "y": [ymin, ymax], "z": [zmin, zmax]},
        "program_bounds_mm": head["bounds_mm"],
        "valve_open": list(profile.valve_open),
        "valve_close": list(profile.valve_close),
        "crosslinker": {"mode": profile.crosslinker.mode, "dwell_s": profile.crosslinker.dwell_s},
        "output": str(out),
        "plan": args.plan,
        "previews": [str(p) for p in previews],
        "time_s": time.perf_counter() - t0,
    }
    if args.report:
        from scaffold.io.files import write_json

        write_json(args.report, report)
    if args.json:
        print(json.dumps(report, indent=2))
    elif not args.quiet:
        spc = np.concatenate([layer.spacings_mm for layer in tp.layers])
        print(
            f"{len(tp.layers)} layers, {tp.path_count} paths, strands D {d:g} mm spaced "
            f"{spc.min():.3f}-{spc.max():.3f} mm, theta {tp.theta_deg:g} deg on {profile.name}\n"
            f"porosity  design {dm.mean():.3f} ({dm.min():.3f}-{dm.max():.3f}), image "
            f"{im.mean():.3f}; error vs image {design.porosity_error_proposed:.1f} % "
            f"({args.spacing}; fit {design.porosity_error_fit:.1f} %, paper "
            f"{design.porosity_error_paper:.1f} %, uniform {design.porosity_error_uniform:.1f} %)\n"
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
