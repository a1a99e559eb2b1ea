"""``scaffold mechanics``: voxel finite-element check of a design (matrix-free, or warp.fem).

``scaffold mechanics DESIGN.json|PART.stl|VOXELS.npy --load compression:z --strain 0.01`` prints
the apparent modulus, reaction force and von Mises statistics, and writes ``--report``,
``--vtu`` and ``--png`` on request. ``scaffold mechanics --curve gyroid --kind network`` sweeps
porosity on periodic unit cells and fits Gibson-Ashby's law.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from scaffold.api.functions import lattice_domain_from_report, parse_load
from scaffold.api.functions import mechanics_versions as _versions
from scaffold.design.surfaces import KIND_NAMES

MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off", ".3mf")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from scaffold.mechanics.materials import DEFAULT_MATERIAL, material_names

    p.add_argument(
        "design",
        nargs="?",
        metavar="DESIGN|STL|VOXELS",
        help="a generate report (.json), a closed mesh (.stl .ply .obj .3mf) or a boolean "
        "voxel volume [z, y, x] (.npy, .npz; needs --voxel)",
    )
    a = p.add_argument_group("analysis")
    a.add_argument(
        "--load",
        default="compression:z",
        metavar="KIND:AXIS",
        help="compression:AXIS or tension:AXIS, AXIS one of x y z (default compression:z)",
    )
    a.add_argument("--strain", type=float, default=0.01, help="applied strain (default 0.01)")
    a.add_argument(
        "--material",
        default=DEFAULT_MATERIAL,
        metavar="NAME|E=MPA,nu=R",
        help=f"{', '.join(material_names())}, or E=<MPa>,nu=<ratio> (default {DEFAULT_MATERIAL})",
    )
    a.add_argument(
        "--voxel",
        type=float,
        metavar="MM",
        help="analysis voxel in mm (a design: default cell size / 16; an STL: default longest "
        "edge / 40; a .npy: its voxel, required)",
    )
    a.add_argument(
        "--coarsen", type=int, default=1, metavar="N", help="merge N^3 voxels of a .npy into one"
    )
    a.add_argument(
        "--all-axes", action="store_true", help="also load along the other two axes (E_x E_y E_z)"
    )
    a.add_argument(
        "--periodic",
        action="store_true",
        help="homogenise one periodic unit cell (a design's cell, or the whole .npy volume)",
    )
    a.add_argument(
        "--drop-islands",
        action="store_true",
        help="remove solid pieces not connected to the load path instead of refusing",
    )
    a.add_argument(
        "--solver",
        choices=("mg-cg", "jacobi-cg", "amg-cg", "scipy-cg", "warp-cg"),
        help="mg-cg (default: matrix-free, geometric multigrid), jacobi-cg (matrix-free, "
        "block Jacobi), or the assembled warp.fem matrix: amg-cg (CPU, PyAMG), scipy-cg, "
        "warp-cg (CUDA); --periodic and --curve use the assembled ones (default amg-cg)",
    )
    a.add_argument(
        "--converge",
        action="store_true",
        help="also solve at 1.25x and 1.5625x the voxel and report the Richardson-extrapolated "
        "modulus with its estimated error",
    )
    a.add_argument("--tol", type=float, default=1e-8, help="CG relative residual (default 1e-8)")
    a.add_argument("--max-iter", type=int, default=20000, help="CG iteration limit")
    a.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    c = p.add_argument_group("modulus curve")
    c.add_argument("--curve", metavar="SURFACE", help="sweep porosity of this surface's unit cell")
    c.add_argument("--kind", default="network", choices=KIND_NAMES, help="(default network)")
    c.add_argument("--porosities", type=float, nargs="+", metavar="P", help="target porosities")
    c.add_argument(
        "--voxels-per-cell", type=int, default=16, metavar="N", help="(default 16) for --curve"
    )
    c.add_argument(
        "--grids",
        type=int,
        default=1,
        metavar="N",
        help="average each unit cell (--curve, or --periodic on a report) over N shifted voxel "
        "grids (default 1; 8 cut the voxel scatter of a TPMS cell from about +-8%% to about "
        "+-1%%, at 8x the time)",
    )
    o = p.add_argument_group("output")
    o.add_argument("--report", metavar="FILE.json", help="write the JSON report here")
    o.add_argument("--json", action="store_true", help="print the JSON report on stdout")
    o.add_argument("--vtu", metavar="FILE.vtu", help="von Mises field for ParaView")
    o.add_argument("--png", metavar="FILE.png", help="stress slices (or the curve) as a figure")
    o.add_argument("-q", "--quiet", action="store_true", help="no progress or summary")


def load_model(args):
    """The voxel model named on the command line (:func:`scaffold.api` reads it)."""
    from scaffold.api.functions import _voxel_model

    return _voxel_model(
        args.design,
        voxel=args.voxel,
        periodic=args.periodic,
        coarsen_by=args.coarsen,
        device=args.device,
    )


def _check_outputs(args) -> None:
    from scaffold.cli.common import check_output_paths

    for flag, value, suffix in (
        ("--vtu", args.vtu, ".vtu"),
        ("--png", args.png, ".png"),
        ("--report", args.report, ".json"),
    ):
        if value is not None and Path(value).suffix.lower() != suffix:
            raise ValueError(f"{flag} {value}: the file must end in {suffix}")
    check_output_paths(args.vtu, args.png, args.report)


def _bone_note(e: float) -> str:
    from scaffold.mechanics.materials import CORTICAL_RANGE_MPA, TRABECULAR_RANGE_MPA

    lo, hi = TRABECULAR_RANGE_MPA
    if e < lo:
        return f"softer than trabecular bone ({lo:g}-{hi:g} MPa): may collapse"
    if e <= hi:
        return f"within trabecular bone's {lo:g}-{hi:g} MPa"
    if e < CORTICAL_RANGE_MPA[0]:
        return "between trabecular and cortical bone"
    if e <= CORTICAL_RANGE_MPA[1]:
        return f"within cortical bone's {CORTICAL_RANGE_MPA[0]:g}-{CORTICAL_RANGE_MPA[1]:g} MPa"
    return "stiffer than cortical bone: risk of stress shielding"


def compression_summary(report: dict) -> str:
    lines = [
        f"{report['model']['name'] or 'model'}: {report['model']['solid_voxels']:,} solid voxels "
        f"of {report['model']['voxel_mm']:g} mm, {report['material']['name']}",
        f"{report['load']} {100 * report['strain']:g}% along {report['axis']}: "
        f"E = {report['youngs_modulus_mpa']:,.1f} MPa at relative density "
        f"{report['relative_density']:.3f} ({_bone_note(report['youngs_modulus_mpa'])})",
        f"reaction {report['reaction_force_n']:,.2f} N over {report['section_area_mm2']:.2f} mm^2;"
        f" von Mises max {report['von_mises_max_mpa']:,.1f} MPa, p99 "
        f"{report['von_mises_p99_mpa']:,.1f}, p95 {report['von_mises_p95_mpa']:,.1f}, "
        f"median {report['von_mises_p50_mpa']:,.1f}",
    ]
    if "all_axes" in report:
        lines.append(
            "E along x y z: "
            + "  ".join(f"{v:,.1f}" for v in report["all_axes"]["youngs_modulus_mpa"].values())
            + " MPa"
        )
    if "convergence" in report:
        c = report["convergence"]
        sizes = ", ".join(f"{v:.4g}" for v in c["voxels_mm"])
        moduli = ", ".join(f"{v:,.1f}" for v in c["moduli_mpa"])
        how = (
            f"Richardson, order {c['order']:.2f}"
            if c["order"] is not None
            else "not monotone in the voxel: the spread"
        )
        lines.append(
            f"convergence: E = {moduli} MPa at voxels {sizes} mm -> {c['extrapolated_mpa']:,.1f} "
            f"MPa, error of the finest about {c['error_mpa']:,.1f} MPa "
            f"({100 * c['relative_error']:.1f}%; {how})"
        )
    t = sum(report["timings_s"].values())
    lines.append(
        f"solved by {report['solver']['name']} in {report['solver']['iterations']} iterations "
        f"on {report['device']}, {t:.1f} s"
    )
    return "\n".join(lines)


def _run_curve(args, material, step) -> int:
    from scaffold.io.files import write_json
    from scaffold.io.stress_figures import plot_modulus_curve
    from scaffold.mechanics.curve import modulus_curve
    from scaffold.mechanics.materials import TRABECULAR_RANGE_MPA

    if args.design:
        raise ValueError("give either a design file or --curve SURFACE, not both")
    curve = modulus_curve(
        args.curve,
        args.kind,
        porosities=args.porosities,
        voxels_per_cell=args.voxels_per_cell,
        grids=args.grids,
        material=material,
        device=args.device,
        solver=args.solver,
        tol=args.tol,
        progress=step,
    )
    report = curve.as_dict()
    report["versions"] = _versions()
    if args.png:
        plot_modulus_curve(args.png, curve, target_range_mpa=TRABECULAR_RANGE_MPA)
    if args.report:
        write_json(args.report, report)
    if args.json:
        print(json.dumps(report, indent=2))
    elif not args.quiet:
        es = material.youngs_modulus_mpa
        print(
            f"{curve.surface} {curve.kind}, {material.name}, "
            f"{curve.voxels_per_cell} voxels per cell (periodic unit cells"
            + (f", each the mean of {curve.grids} shifted grids)" if curve.grids > 1 else ")")
        )
        print("porosity  rel.density   E/Es      E [MPa]")
        for p, r, e in zip(
            curve.porosity, curve.relative_density, curve.relative_modulus, strict=True
        ):
            print(f"  {p:.3f}     {r:.3f}     {e:.4f}   {e * es:10,.1f}")
        print(
            f"Gibson-Ashby fit: E/Es = {curve.constant:.3f} * rho^{curve.exponent:.2f} "
            f"(R^2 {curve.r_squared:.4f})"
        )
        lo, hi = TRABECULAR_RANGE_MPA
        if lo / es < curve.constant:
            rho_lo = curve.relative_density_for(lo / es)
            rho_hi = min(curve.relative_density_for(hi / es), 1.0)
            lo_s, hi_s = curve.relative_density.min(), curve.relative_density.max()
            note = ""
            if rho_lo < lo_s or rho_hi > hi_s:
                note = f" (extrapolated: the cells sampled {lo_s:.2f}-{hi_s:.2f})"
            print(
                f"trabecular bone ({lo:g}-{hi:g} MPa): relative density {rho_lo:.3f}-"
                f"{rho_hi:.3f}, porosity {1 - rho_hi:.3f}-{1 - rho_lo:.3f}{note}"
            )
    return 0


def run(args) -> int:
    from scaffold.cli.common import stage_progress
    from scaffold.io.files import write_json
    from scaffold.mechanics.elasticity import homogenize, homogenize_lattice
    from scaffold.mechanics.materials import parse_material

    material = parse_material(args.material)
    _check_outputs(args)
    if args.curve is None and not args.design:
        raise ValueError("give a design file (.json, .stl, .npy) or --curve SURFACE")
    if (
        args.grids != 1
        and args.curve is None
        and not (args.periodic and str(args.design).lower().endswith(".json"))
    ):
        raise ValueError(
            "--grids averages periodic unit cells: use it with --curve SURFACE or with "
            "--periodic on a generate report (.json)"
        )
    if args.converge and (args.periodic or args.curve is not None):
        raise ValueError("--converge checks a compression test; drop --periodic and --curve")
    if args.converge and Path(args.design).suffix.lower() in (".npy", ".npz"):
        raise ValueError(
            "--converge rebuilds the model at coarser voxels: give a generate report "
            "(.json) or a closed mesh, not a voxel volume"
        )
    load, axis = parse_load(args.load)
    stages = len(args.porosities or range(6)) if args.curve is not None else 5
    step, close = stage_progress(stages, quiet=args.quiet)
    try:
        if args.curve is not None:
            return _run_curve(args, material, step)
        step("voxelise")
        model = load_model(args)
        solve = {
            "solver": args.solver,
            "tol": args.tol,
            "max_iter": args.max_iter,
            "device": args.device,
        }
        if args.periodic:
            if args.vtu or args.png:
                raise ValueError("--vtu and --png show a compression test; drop --periodic")
            if args.grids == 1:
                h = homogenize(model, material, **solve)
            else:
                solve.pop("max_iter")
                lattice, _ = lattice_domain_from_report(
                    json.loads(Path(args.design).read_text()), args.design
                )
                h = homogenize_lattice(
                    lattice,
                    material,
                    voxels_per_cell=round(min(lattice.cell_size) / model.voxel),
                    grids=args.grids,
                    **solve,
                )
            report = {
                "youngs_modulus_mpa": h.engineering_constants()[f"E_{axis}_mpa"],
                "relative_density": h.relative_density,
                "homogenized": {
                    "stiffness_mpa": h.stiffness_mpa.tolist(),
                    "voigt_order": ["xx", "yy", "zz", "yz", "xz", "xy"],
                    **h.engineering_constants(),
                },
                "material": material.as_dict(),
                "model": {
                    "name": model.name,
                    "voxel_mm": model.voxel,
                    "shape_zyx": list(model.shape),
                },
                "solver": {"name": h.solver, "iterations": h.iterations},
                "voxel_grids": {"count": h.grids, "modulus_spread": h.modulus_spread},
                "device": h.device,
                "timings_s": h.timings_s,
                "versions": _versions(),
            }
            if args.report:
                write_json(args.report, report)
            if args.json:
                print(json.dumps(report, indent=2))
            elif not args.quiet:
                c = report["homogenized"]
                grids = f", mean of {h.grids} shifted voxel grids" if h.grids > 1 else ""
                print(
                    f"{model.name}: periodic unit cell, relative density "
                    f"{h.relative_density:.3f}, {material.name}{grids}"
                )
                print("E x y z  " + "  ".join(f"{c[f'E_{a}_mpa']:,.1f}" for a in "xyz") + " MPa")
                print(
                    "G yz xz xy  "
                    + "  ".join(f"{c[f'G_{a}_mpa']:,.1f}" for a in ("yz", "xz", "xy"))
                    + " MPa"
                )
                print(f"nu xy xz yz  {c['nu_xy']:.3f} {c['nu_xz']:.3f} {c['nu_yz']:.3f}")
            return 0
        if args.converge:
            from scaffold.api.functions import all_axes_moduli, compression_report
            from scaffold.mechanics.convergence import converge

            kwargs = dict(strain=args.strain, load=load, drop_islands=args.drop_islands, **solve)

            def build(voxel, _args=args):
                if voxel == model.voxel:
                    return model
                return load_model(argparse.Namespace(**{**vars(_args), "voxel": voxel}))

            conv = converge(build, model.voxel, material, axis=axis, progress=step, **kwargs)
            result = conv.results[0]
            extra = {"convergence": conv.as_dict()}
            if args.all_axes:
                extra["all_axes"] = all_axes_moduli(result, model, material, **kwargs)
            report = compression_report(result, model, material, extra=extra)
        else:
            from scaffold.api.functions import mechanics

            stiffness = mechanics(
                model,
                load=args.load,
                strain=args.strain,
                material=material,
                all_axes=args.all_axes,
                drop_islands=args.drop_islands,
                progress=step,
                **solve,
            )
            result = stiffness.result
            report = stiffness.report
    finally:
        close()
    if args.vtu:
        from scaffold.io.vtu import write_stress_vtu

        write_stress_vtu(args.vtu, result)
    if args.png:
        from scaffold.io.stress_figures import plot_stress_slices

        plot_stress_slices(args.png, result, voxel=model.voxel)
    if args.report:
        write_json(args.report, report)
    if args.json:
        print(json.dumps(report, indent=2))
    elif not args.quiet:
        print(compression_summary(report))
        written = [p for p in (args.report, args.vtu, args.png) if p]
        if written:
            print("wrote     " + ", ".join(written), file=sys.stdout)
    return 0
