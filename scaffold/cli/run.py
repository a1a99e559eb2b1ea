"""``scaffold run``: CT scan -> analysis -> porosity map -> graded TPMS STL and/or G-code.

The stages are the other commands' library functions: :func:`scaffold.pipeline.run.run_pipeline`
(``scaffold analyze`` + ``scaffold generate --porosity MAP``), ``scaffold toolpath`` on the same
scan at the same scale and :func:`scaffold.printer.verify.verify_gcode` on what it wrote. Every
output lands in ``--output-dir``: the mesh, the G-code and its plan, a JSON report per stage plus
``run.json``, the figures, ``report.html`` (one page, images embedded) and ``recipe.toml`` (the
resolved options: ``scaffold run DIR/recipe.toml`` does it again).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

from scaffold.pipeline.run import DEFAULT_POROSITY_LIMITS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "input",
        metavar="INPUT",
        help="CT scan: anything `scaffold analyze` reads (TIFF stack, DICOM, NRRD, PNG series, "
        ".npy/.npz)",
    )
    p.add_argument(
        "-o",
        "--output-dir",
        required=True,
        metavar="DIR",
        help="folder for every output (created; its parent must exist)",
    )
    s = p.add_argument_group("scan")
    s.add_argument(
        "--voxel-size", type=float, nargs="+", metavar="MM", help="1 or 3 values (z y x), mm"
    )
    s.add_argument(
        "--roi-box",
        type=int,
        nargs=6,
        metavar=("Z0", "Z1", "Y0", "Y1", "X0", "X1"),
        help="analyse and print this voxel index box (half-open)",
    )
    s.add_argument(
        "--threshold",
        default="auto",
        help="auto (200 HU on CT in Hounsfield units, else otsu), otsu, gradient, "
        "multi-otsu:K or a grey value",
    )
    s.add_argument("--invert", action="store_true", help="bone is the dark phase")
    s.add_argument("--smooth", type=float, default=0.0, metavar="SIGMA", help="voxels (0)")
    s.add_argument(
        "--window",
        type=float,
        metavar="MM",
        help="porosity-map window on the scan, mm (default: one unit cell at print scale)",
    )
    s.add_argument(
        "--no-thickness", action="store_true", help="skip local thickness (Tb.Th, Tb.Sp): faster"
    )
    z = p.add_argument_group("scale (default --size 10)").add_mutually_exclusive_group()
    z.add_argument(
        "--size",
        type=float,
        metavar="MM",
        help="longest edge of the printed part, mm (sets the scale)",
    )
    z.add_argument("--scale", type=float, help="print mm per scan mm")
    g = p.add_argument_group("graded scaffold (STL)")
    g.add_argument("--no-scaffold", action="store_true", help="no TPMS scaffold, G-code only")
    g.add_argument("--surface", default="gyroid", metavar="NAME", help="TPMS surface (gyroid)")
    g.add_argument("--kind", default="network", choices=("network", "sheet"))
    g.add_argument(
        "--cell-size", type=float, default=2.5, metavar="MM", help="unit cell on the part (2.5)"
    )
    g.add_argument("--voxel", type=float, metavar="MM", help="grid spacing (cell size / 25)")
    g.add_argument(
        "--porosity-limits",
        type=float,
        nargs=2,
        default=list(DEFAULT_POROSITY_LIMITS),
        metavar=("LO", "HI"),
        help="clip the bone's porosity map to this range (default 0.4 0.9)",
    )
    g.add_argument(
        "--correct",
        action="store_true",
        help="re-calibrate per region until each is within 0.005 of its target",
    )
    t = p.add_argument_group("direct-print toolpath (G-code)")
    t.add_argument("--no-toolpath", action="store_true", help="no G-code, STL only")
    t.add_argument(
        "--printer", default="cellink-biox", metavar="PROFILE", help="profile (cellink-biox)"
    )
    t.add_argument("--nozzle", type=float, default=0.25, metavar="MM", help="strand D (0.25)")
    t.add_argument("--layers", type=int, help="layer count (default: part height / nozzle)")
    t.add_argument("--theta", type=float, default=90.0, metavar="DEG", help="layer angle (90)")
    t.add_argument("--close", type=float, metavar="MM", help="outline closing radius (8 D)")
    t.add_argument("--min-hole", type=float, metavar="MM2", help="smaller holes are filled")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress or summary")


def _threshold(text: str):
    try:
        return float(text)
    except ValueError:
        return text


def _toolpath_argv(args, source: str, scale: float, folder: Path, threshold) -> list[str]:
    """The ``scaffold toolpath`` command line this run stands for."""
    argv = [
        source,
        "--printer",
        args.printer,
        "--nozzle",
        repr(args.nozzle),
        "--scale",
        repr(scale),
        "--theta",
        repr(args.theta),
        "--threshold",
        str(threshold),
        "--smooth",
        repr(args.smooth),
        "-o",
        str(folder / "print.gcode"),
        "--plan",
        str(folder / "print-plan.json"),
        "--report",
        str(folder / "toolpath.json"),
        "--preview",
        str(folder / "figures" / "toolpath"),
        "-q",
    ]
    if args.invert:
        argv.append("--invert")
    for flag, value in (
        ("--layers", args.layers),
        ("--close", args.close),
        ("--min-hole", args.min_hole),
    ):
        if value is not None:
            argv += [flag, repr(value)]
    return argv


def _run_toolpath(args, volume, scale: float, folder: Path, threshold) -> dict:
    """Plan and write the G-code with ``scaffold toolpath``; returns its report and argv."""

    from scaffold.cli import toolpath

    with tempfile.TemporaryDirectory() as tmp:
        source = args.input
        if args.roi_box is not None or args.voxel_size is not None:
            from scaffold.io.nrrd_nifti import write_raw_nrrd

            # exactly the voxels (and size) analysed, streamed: never whole in memory
            source = str(Path(tmp) / "scan.nrrd")
            write_raw_nrrd(source, volume)
        argv = _toolpath_argv(args, source, scale, folder, threshold)
        sub = argparse.ArgumentParser(prog="scaffold toolpath")
        toolpath.add_arguments(sub)
        try:
            toolpath.run(sub.parse_args(argv))
        except ValueError as exc:
            raise ValueError(
                f"toolpath stage: {exc} (the files of the stages before it are in "
                f"{folder}; --no-toolpath skips this stage)"
            ) from None
    with open(folder / "toolpath.json", encoding="utf-8") as fh:
        report = json.load(fh)
    if source != args.input:
        argv[0] = f"<{args.input} cropped/resized as analysed>"
    report["command"] = "scaffold toolpath " + " ".join(argv)
    return report


def _verify(folder: Path, printer: str) -> dict:
    from scaffold.io.files import write_json
    from scaffold.io.toolpath import read_toolpath_json
    from scaffold.printer.profiles import load_profile
    from scaffold.printer.verify import verify_gcode

    text = (folder / "print.gcode").read_text(encoding="utf-8")
    report = verify_gcode(
        text, load_profile(printer), plan=read_toolpath_json(folder / "print-plan.json")
    )
    report["file"] = str(folder / "print.gcode")
    write_json(folder / "verify.json", report)
    return report


def _um(v):
    return "n/a" if v is None else f"{v * 1000:.0f} um"


def summary(run: dict, folder: Path) -> str:
    """The human summary: what was made, how close it came, where every file went."""
    a = run["analysis"]
    lines = [
        f"scan      {a['source']}: {' x '.join(map(str, a['shape_zyx']))} voxels, "
        f"{a['voxel_size_mm'][-1] * 1000:.3g} um; BV/TV {a['bv_tv']:.3f}, porosity "
        f"{a['porosity']:.3f}, Tb.Th {_um(a.get('tb_th_mm'))}, Tb.Sp {_um(a.get('tb_sp_mm'))}",
        f"scale     x{run['scale']:.4g}: the {max(run['scan_extent_mm_zyx']):.4g} mm scan -> a "
        + " x ".join(f"{v:.3g}" for v in run["part_extent_mm_zyx"][::-1])
        + f" mm part (x y z); porosity window {run['window_mm']:.3g} mm on the scan = "
        f"{run['window_print_mm']:.3g} mm on the part",
    ]
    if "scaffold" in run:
        s = run["scaffold"]
        lines.append(
            f"scaffold  {run['spec']['surface']} {run['spec']['kind']} graded by the map: "
            f"porosity target {s['porosity_target']:.3f}, voxel {s['porosity_voxel']:.3f}, mesh "
            f"{s['porosity_mesh']:.3f}; worst of {s['regions']} regions off by "
            f"{s['region_max_error']:.3f}; {s['triangles']:,} triangles, "
            f"watertight: {'yes' if s['watertight'] else 'NO'}"
        )
    if "toolpath" in run:
        t, v = run["toolpath"], run["verify"]
        lines.append(
            f"toolpath  {t['layers']} layers, {t['paths']} paths on {t['printer']}, D "
            f"{t['nozzle_mm']:g} mm: porosity design {t['porosity_design']['mean']:.3f} vs image "
            f"{t['porosity_image_mean']:.3f} (error {t['porosity_error_proposed']:.1f} %, uniform "
            f"design {t['porosity_error_uniform']:.1f} %); verify: "
            + ("OK" if v["ok"] else f"{len(v['errors'])} FAILED checks")
        )
    if run["warnings"]:
        lines.append(f"warnings  {len(run['warnings'])} (above, and in run.json)")
    files = run["files"]
    lines.append(f"wrote into {folder}/ in {run['time_s']:.1f} s:")
    for what, key in (
        ("mesh", "mesh"),
        ("G-code", "gcode"),
        ("plan", "plan"),
        ("map", "porosity_map"),
        ("reports", "reports"),
        ("figures", "figures"),
        ("HTML", "html"),
        ("recipe", "recipe"),
    ):
        if key not in files:
            continue
        value = files[key]
        if isinstance(value, list):
            value = ", ".join(Path(v).name for v in value)
        if key == "figures":
            value = f"{Path(files['figures_dir'])}/ ({len(files['figures'])} PNG)"
        if key == "html":
            value += "   <- open in a browser"
        if key == "recipe":
            value += f"   (scaffold run {value} reproduces this run)"
        lines.append(f"  {what:9s} {value}")
    return "\n".join(lines)


def run(args) -> int:
    from scaffold.api.functions import BONE_HU
    from scaffold.cli.common import stage_progress
    from scaffold.imaging.analysis import crop_box
    from scaffold.io.figures import write_figures
    from scaffold.io.files import atomic_write, write_json
    from scaffold.io.images import open_volume
    from scaffold.io.maps import save_porosity_map
    from scaffold.io.mesh import export_mesh
    from scaffold.pipeline.recipes import dump_recipe, resolved_recipe
    from scaffold.pipeline.run import PipelineSpec, run_pipeline

    t0 = time.perf_counter()
    if args.no_scaffold and args.no_toolpath:
        raise ValueError("--no-scaffold and --no-toolpath leave nothing to make; drop one")
    if args.voxel_size is not None and len(args.voxel_size) not in (1, 3):
        raise ValueError(
            f"--voxel-size takes one value or three (z y x), got {len(args.voxel_size)}"
        )
    folder = Path(args.output_dir)
    if not folder.resolve().parent.is_dir():
        raise ValueError(f"cannot make {folder}: its parent folder does not exist")
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"--output-dir {folder} is a file, not a folder")
    if not args.no_toolpath:
        from scaffold.printer.profiles import load_profile

        load_profile(args.printer)  # an unknown profile is refused before any work
    spec = PipelineSpec(
        size_mm=None if args.scale is not None else (args.size or 10.0),
        scale=args.scale,
        threshold="otsu",
        invert=args.invert,
        smooth_sigma=args.smooth,
        window_mm=args.window,
        thickness=not args.no_thickness,
        surface=args.surface,
        kind=args.kind,
        cell_size=args.cell_size,
        voxel=args.voxel,
        porosity_limits=tuple(args.porosity_limits),
        make_scaffold=not args.no_scaffold,
        correct_regions=args.correct,
        device=args.device,
    )
    voxel = None
    if args.voxel_size is not None:
        voxel = args.voxel_size[0] if len(args.voxel_size) == 1 else tuple(args.voxel_size)
    volume = open_volume(args.input, voxel_size=voxel)
    if args.roi_box is not None:
        volume = crop_box(volume, args.roi_box)
    threshold = _threshold(args.threshold)
    if threshold == "auto":
        threshold = BONE_HU if volume.meta.get("units") == "HU" else "otsu"
    spec = dataclasses.replace(spec, threshold=threshold)

    caught = []
    step, close = stage_progress(18, quiet=args.quiet)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = run_pipeline(volume, spec, progress=step)
            folder.mkdir(exist_ok=True)
            files = {"reports": []}
            fig_dir = folder / "figures"
            step("figures")
            figures = [Path(f) for f in write_figures(result.analysis, fig_dir)]
            files["figures_dir"] = str(fig_dir)
            analysis_report = dict(result.analysis.report)
            analysis_report["figures"] = [str(f) for f in figures]
            pm_path = save_porosity_map(
                folder / "porosity_map.npz",
                result.analysis.porosity_map,
                slices=result.analysis.porosity_slices,
            )
            analysis_report["porosity_map"]["path"] = str(pm_path)
            files["porosity_map"] = str(pm_path)
            files["reports"].append(str(write_json(folder / "analysis.json", analysis_report)))
            run_report = {
                "input": str(args.input),
                **result.report,
                "analysis": {
                    "source": volume.source,
                    "shape_zyx": list(volume.shape),
                    "voxel_size_mm": list(volume.voxel_size_mm),
                    **{
                        k: result.analysis.report.get(k)
                        for k in ("bv_tv", "porosity", "tb_th_mm", "tb_sp_mm", "tb_n_per_mm")
                    },
                    "threshold": result.analysis.report["segmentation"]["threshold"],
                    "threshold_method": result.analysis.report["segmentation"]["method"],
                },
            }
            if result.scaffold is not None:
                step("writing the mesh")
                rep = result.scaffold.report
                if not rep["watertight"]:
                    raise ValueError(
                        "the graded scaffold's mesh is not watertight (try a finer --voxel); "
                        "no mesh was written"
                    )
                stl = export_mesh(result.scaffold.mesh, folder / f"{spec.surface}.stl")
                files["mesh"] = str(stl)
                files["reports"].append(str(write_json(folder / f"{spec.surface}.json", rep)))
                from scaffold.io.html_report import write_sections_figure

                figures.append(
                    write_sections_figure(result.scaffold.mesh, fig_dir / "scaffold_sections.png")
                )
            if not args.no_toolpath:
                step("toolpath")
                tp = _run_toolpath(args, volume, result.scale, folder, threshold)
                files["gcode"] = tp["output"]
                files["plan"] = tp["plan"]
                files["reports"].append(str(folder / "toolpath.json"))
                figures.extend(Path(p) for p in tp["previews"])
                step("verify")
                ver = _verify(folder, args.printer)
                files["reports"].append(str(folder / "verify.json"))
                run_report["toolpath"] = {
                    k: tp[k]
                    for k in (
                        "layers",
                        "paths",
                        "printer",
                        "nozzle_mm",
                        "porosity_design",
                        "porosity_image_mean",
                        "porosity_error_proposed",
                        "porosity_error_uniform",
                        "material_volume_mm3",
                        "estimated_time_s",
                        "command",
                    )
                }
                run_report["verify"] = {
                    "ok": ver["ok"],
                    "errors": ver["errors"],
                    "regions": ver["regions"],
                    "min_strand_gap_mm": ver["min_strand_gap_mm"],
                }
                tp_rows = ver["regions"]
            else:
                tp_rows, tp, ver = [], None, None
            step("report")
            series = []
            if result.scaffold is not None:
                rows = result.scaffold.report["porosity_regions"]
                series.append(
                    (
                        "graded scaffold (voxels)",
                        [r["target"] for r in rows],
                        [r["achieved"] for r in rows],
                    )
                )
            if tp_rows:
                series.append(
                    (
                        "G-code (eq. 4 on the strands read back)",
                        [r["target_porosity"] for r in tp_rows],
                        [r["achieved_porosity"] for r in tp_rows],
                    )
                )
            from scaffold.io.html_report import write_agreement_figure

            figures.append(write_agreement_figure(series, fig_dir / "porosity_agreement.png"))
            files["figures"] = [str(f) for f in figures]
        run_report["warnings"] = sorted({str(w.message) for w in caught})
        recipe = resolved_recipe(args, source=getattr(getattr(args, "_recipe", None), "path", None))
        recipe_text = dump_recipe(
            recipe["options"],
            comment=f"scaffold run recipe, resolved {time.strftime('%Y-%m-%d %H:%M:%S')}\n"
            "re-run exactly: scaffold run recipe.toml (flags after it override)",
        )
        with atomic_write(folder / "recipe.toml", "w") as fh:
            fh.write(recipe_text)
        files["recipe"] = str(folder / "recipe.toml")
        files["html"] = str(folder / "report.html")
        files["reports"].insert(0, str(folder / "run.json"))
        run_report["recipe"] = recipe
        run_report["files"] = files
        run_report["time_s"] = time.perf_counter() - t0
        from scaffold.io.html_report import write_html

        write_html(folder / "report.html", html_page(run_report, result, tp, ver, recipe_text))
        run_report["time_s"] = time.perf_counter() - t0
        write_json(folder / "run.json", run_report)
    finally:
        close()
    for w in run_report["warnings"]:
        print(f"scaffold: warning: {w}", file=sys.stderr)
    if not args.quiet:
        print(summary(run_report, folder))
    return 0 if ver is None or ver["ok"] else 1


def _views(result, tp: dict | None) -> list:
    """The report's 3-D views: the scaffold (decimated) and the toolpath layers (its plan)."""
    from scaffold.io.viewer3d import mesh_view, toolpath_view

    views = []
    if result.scaffold is not None:
        views.append(mesh_view(result.scaffold.mesh, title="graded scaffold"))
    if tp is not None and tp.get("plan"):
        from scaffold.io.toolpath import read_toolpath_json

        views.append(toolpath_view(read_toolpath_json(tp["plan"]), title="toolpath layers"))
    return views


def html_page(run: dict, result, tp: dict | None, ver: dict | None, recipe_text: str) -> str:
    """The run's one-page report (key numbers, achieved-vs-target tables, figures)."""
    from scaffold.io.html_report import Figure, Table, render_html

    a = result.analysis.report
    keys = [
        ("bone volume fraction BV/TV", f"{a['bv_tv']:.3f}"),
        ("bone porosity", f"{a['porosity']:.3f}"),
        ("trabecular thickness Tb.Th", _um(a.get("tb_th_mm"))),
        ("trabecular spacing Tb.Sp", _um(a.get("tb_sp_mm"))),
        ("print scale (mm per scan mm)", f"x{run['scale']:.3g}"),
    ]
    tables = []
    if result.scaffold is not None:
        s = result.scaffold.report
        keys += [
            ("scaffold porosity: target", f"{s['porosity_target']:.3f}"),
            ("scaffold porosity: mesh", f"{s['porosity_mesh']:.3f}"),
            ("scaffold watertight", "yes" if s["watertight"] else "NO"),
        ]
        tables.append(
            Table(
                title="Graded scaffold: achieved vs target porosity per region",
                headers=["region", "x y z from [mm]", "to [mm]", "target", "achieved", "error"],
                rows=[
                    [
                        r["index"],
                        " ".join(f"{b[0]:.2f}" for b in r["bounds_mm"]),
                        " ".join(f"{b[1]:.2f}" for b in r["bounds_mm"]),
                        r["target"],
                        r["achieved"],
                        r["achieved"] - r["target"],
                    ]
                    for r in s["porosity_regions"]
                ],
                note=f"voxel porosity per region of {s['porosity_region_size_mm'][0]:.3g} mm; "
                f"whole part: target {s['porosity_target']:.4f}, voxel {s['porosity_voxel']:.4f}, "
                f"mesh {s['porosity_mesh']:.4f}; {s['triangles']:,} triangles, {s['bodies']} "
                f"body. The target is the scan's porosity map, clipped to "
                f"{run['porosity_map_on_part']['limits'][0]:g}-"
                f"{run['porosity_map_on_part']['limits'][1]:g} "
                f"({run['porosity_map_on_part']['clipped_low']} map voxels raised, "
                f"{run['porosity_map_on_part']['clipped_high']} lowered).",
            )
        )
    if tp is not None:
        keys += [
            ("G-code porosity error vs image", f"{tp['porosity_error_proposed']:.1f} %"),
            ("uniform design's error", f"{tp['porosity_error_uniform']:.1f} %"),
            ("G-code verify", "OK" if ver["ok"] else "FAILED"),
        ]
        tables.append(
            Table(
                title="Direct-print toolpath: achieved vs target porosity per region",
                headers=["layers", "bounds x0 y0 x1 y1 [mm]", "target", "achieved", "error"],
                rows=[
                    [
                        f"{r['layers'][0]}-{r['layers'][1]}",
                        " ".join(f"{b:.2f}" for b in r["bounds"]),
                        r["target_porosity"],
                        r["achieved_porosity"],
                        r["achieved_porosity"] - r["target_porosity"],
                    ]
                    for r in ver["regions"]
                ],
                note="achieved = eq. 4 on the strand spacings read back from the G-code by "
                "scaffold verify; target = the plan's. Against the image: design porosity "
                f"{tp['porosity_design']['mean']:.3f} vs image {tp['porosity_image_mean']:.3f}, "
                f"mean relative error {tp['porosity_error_proposed']:.1f} % (a uniform design: "
                f"{tp['porosity_error_uniform']:.1f} %). "
                + ("" if ver["ok"] else f"{len(ver['errors'])} verify checks FAILED."),
            )
        )
    measures = [
        ("BV/TV", a.get("bv_tv"), ""),
        ("porosity", a.get("porosity"), ""),
        ("Tb.Th", a.get("tb_th_mm"), "mm"),
        ("Tb.Sp", a.get("tb_sp_mm"), "mm"),
        ("Tb.N", a.get("tb_n_per_mm"), "1/mm"),
        ("BS/BV", a.get("bs_bv_per_mm"), "1/mm"),
        ("Euler number (26-conn.)", a.get("euler_number"), ""),
        ("Conn.D", a.get("conn_d_per_mm3"), "1/mm^3"),
        ("DA", a.get("da"), ""),
        ("MTPT", (a.get("mtpt_mm") or {}).get("mean"), "mm"),
        ("segmentation threshold", a["segmentation"]["threshold"], a["segmentation"]["method"]),
    ]
    tables.append(
        Table(
            title="The scan",
            headers=["measure", "value", "unit / note"],
            rows=[[n, v, u] for n, v, u in measures if v is not None],
            note=f"{a['input']['source']}: {' x '.join(map(str, a['input']['shape_zyx']))} "
            f"voxels [z, y, x] of {a['input']['voxel_size_mm'][-1] * 1000:.4g} um "
            "(full report: analysis.json).",
        )
    )
    if run.get("warnings"):
        tables.append(
            Table(
                title="Warnings",
                headers=["message"],
                rows=[[w] for w in run["warnings"]],
                note="also in run.json; the run went on and every file was written",
            )
        )
    captions = {
        "segmentation": "bone found by the threshold, tinted red",
        "thickness": "local thickness of bone and of pores (Hildebrand & Rueegsegger)",
        "porosity_map": "moving-window porosity the scaffold is graded by",
        "quantized": "slice quantised for the profiles",
        "profiles": "column/row mean profiles and their Bezier fits (Ahsan et al. Fig. 4)",
        "scaffold_sections": "the graded scaffold's mesh cut at three heights",
        "porosity_maps": "design (eq. 4) beside image porosity, first bi-layer (Fig. 9)",
        "porosity_agreement": "every region: achieved against target porosity",
    }
    figures = [
        Figure(
            title=Path(f).stem.replace("_", " "),
            png=f,
            caption=captions.get(
                Path(f).stem, "toolpath layer coloured by strand spacing, links red"
            ),
        )
        for f in run["files"]["figures"]
    ]
    files = [(k, v) for k, v in run["files"].items() if isinstance(v, str)]
    files += [("report", r) for r in run["files"]["reports"]]
    views = _views(result, tp)
    return render_html(
        title=f"scaffold run: {Path(run['input']).name}",
        subtitle=f"{time.strftime('%Y-%m-%d %H:%M')}, {run['time_s']:.1f} s on "
        f"{a['parameters']['device']}; lengths in mm, porosity = void fraction",
        key_numbers=keys,
        tables=tables,
        figures=figures,
        files=files,
        recipe=recipe_text,
        views=views,
    )
