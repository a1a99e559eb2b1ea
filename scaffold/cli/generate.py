"""``scaffold generate``: a TPMS scaffold to a closed mesh file and a JSON report."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import threading
from pathlib import Path

from scaffold.cli.common import stage_progress, summary
from scaffold.design.surfaces import KIND_NAMES, SURFACE_NAMES
from scaffold.meshing.marching_cubes import MESHERS


def add_design_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by commands that build a lattice in a domain."""
    g = p.add_argument_group("lattice")
    g.add_argument(
        "--surface",
        default="gyroid",
        metavar="NAME",
        help=f"TPMS surface: {', '.join(SURFACE_NAMES)} (default gyroid)",
    )
    g.add_argument(
        "--kind",
        default="network",
        choices=KIND_NAMES,
        help="network: solid where phi <= c; sheet: solid where |phi| <= t",
    )
    g.add_argument(
        "--porosity",
        default="0.7",
        metavar="P",
        help="target void fraction: a number (default 0.7), linear:AXIS:P0:P1, "
        "radial:P_CENTRE:P_EDGE, or a porosity map (.npz/.npy/.tif, [z, y, x])",
    )
    g.add_argument(
        "--map-voxel",
        type=float,
        nargs="+",
        metavar="MM",
        help="voxel of a porosity / cell-size map: one value or z y x (a .npz from "
        "'scaffold analyze --porosity-map' carries its own); N voxels of V mm cover N*V mm",
    )
    g.add_argument(
        "--map-origin",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="where the map's corner (the outer corner of its first voxel) sits, mm from the "
        "domain's corner (default: at the corner)",
    )
    g.add_argument(
        "--cell-size",
        nargs="+",
        default=["2.5"],
        metavar="A",
        help="unit-cell size in mm: one value or x y z (default 2.5), "
        "linear:AXIS:A0:A1, or a map file",
    )
    g.add_argument(
        "--term",
        type=float,
        nargs=6,
        action="append",
        default=[],
        metavar=("A", "HX", "HY", "HZ", "LAMBDA", "P"),
        help="a term of the periodic surface (eq. 10): A cos(2pi h.r/a/lambda + p); repeat",
    )
    g.add_argument(
        "--blend",
        metavar="SURFACE:DIR:POS:WIDTH",
        help="blend into a second surface along x, y, z or radial (from the z axis), "
        "half-way at POS mm over WIDTH mm, e.g. schwarz-d:radial:3:1",
    )
    g.add_argument(
        "--fractal",
        metavar="RATIO:AMPLITUDE",
        help="hierarchical pores: add AMPLITUDE x the surface at RATIO x finer (e.g. 3:0.3)",
    )
    d = p.add_argument_group("domain (default --box 10 10 10)").add_mutually_exclusive_group()
    d.add_argument("--box", type=float, nargs=3, metavar=("X", "Y", "Z"), help="box edges, mm")
    d.add_argument(
        "--cylinder",
        type=float,
        nargs=2,
        metavar=("D", "H"),
        help="cylinder along z: diameter and height, mm",
    )
    d.add_argument("--sphere", type=float, metavar="D", help="sphere diameter, mm")
    d.add_argument(
        "--domain",
        metavar="FILE",
        help="closed triangle mesh (.stl .obj .ply .off .3mf, mm, kept where it is)",
    )
    p.add_argument(
        "--shell",
        type=float,
        default=0.0,
        metavar="MM",
        help="dense skin of this thickness over the sides (top and bottom stay open)",
    )
    r = p.add_argument_group("resolution (default --voxel = cell size / 25)")
    r = r.add_mutually_exclusive_group()
    r.add_argument("--voxel", type=float, metavar="MM", help="voxel (node spacing), mm")
    r.add_argument("--grid", type=int, metavar="N", help="nodes along the longest domain edge")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    p.add_argument(
        "--threads",
        type=int,
        metavar="N",
        help="CPU threads for Warp's CPU slabs, VTK and NumPy/BLAS (default: all usable cores)",
    )


MAP_SUFFIXES = (".npz", ".npy", ".tif", ".tiff")


def _map_or_spec(text: str, args, what: str):
    """A grading string, or a map file turned into a :class:`SampledField`."""
    from pathlib import Path

    from scaffold.design.grading import SampledField

    if Path(text).suffix.lower() not in MAP_SUFFIXES:
        return text
    from scaffold.io.maps import load_porosity_map

    voxel = (
        args.map_voxel if args.map_voxel is None or len(args.map_voxel) > 1 else (args.map_voxel[0])
    )
    pmap = load_porosity_map(text, voxel_size=voxel)
    values = pmap.porosity if pmap.porosity.ndim == 3 else pmap.porosity[None]
    return SampledField.from_voxels(
        values,
        voxel=tuple(pmap.voxel_size_mm[::-1]),
        corner=tuple(args.map_origin) if args.map_origin else (0.0, 0.0, 0.0),
        description=f"{what} map {Path(text).name}",
    )


def design_from_args(args):
    """(Lattice, Domain, Grid) from parsed options."""
    from scaffold.design.grading import Blend, Fractal
    from scaffold.design.specs import Domain, Grid, Lattice

    porosity = _map_or_spec(args.porosity, args, "porosity")
    if isinstance(porosity, str):
        try:
            porosity = float(porosity)
        except ValueError:
            pass
    cell = args.cell_size
    if len(cell) == 1:
        cell = _map_or_spec(cell[0], args, "cell size")
        if isinstance(cell, str) and not cell.startswith(("linear:", "radial:")):
            cell = _float(cell, "--cell-size")
    elif len(cell) == 3:
        cell = tuple(_float(c, "--cell-size") for c in cell)
    else:
        raise ValueError(f"--cell-size takes one value or three (x y z), got {len(cell)}")
    fractal = None
    if args.fractal:
        parts = args.fractal.split(":")
        if len(parts) != 2:
            raise ValueError(f"--fractal {args.fractal!r}: expected RATIO:AMPLITUDE, e.g. 3:0.3")
        fractal = Fractal(
            ratio=_float(parts[0], "--fractal"), amplitude=_float(parts[1], "--fractal")
        )
    lattice = Lattice(
        surface=args.surface,
        kind=args.kind,
        porosity=porosity,
        cell_size=cell,
        terms=tuple(map(tuple, args.term)),
        blend=Blend.parse(args.blend) if args.blend else None,
        fractal=fractal,
    )
    if args.domain:
        from scaffold.io.mesh import load_domain

        domain = load_domain(args.domain, shell=args.shell)
    elif args.cylinder:
        domain = Domain.cylinder(*args.cylinder, shell=args.shell)
    elif args.sphere is not None:
        domain = Domain.sphere(args.sphere, shell=args.shell)
    else:
        domain = Domain.box(*(args.box or (10.0, 10.0, 10.0)), shell=args.shell)
    if args.grid is not None:
        grid = Grid.covering(domain, nodes=args.grid)
    else:
        voxel = args.voxel if args.voxel is not None else lattice.min_cell_size / 25
        grid = Grid.covering(domain, voxel=voxel)
    return lattice, domain, grid


def _float(text, option: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{option}: {text!r} is not a number") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_design_arguments(p)
    o = p.add_argument_group("output")
    o.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="FILE",
        help="mesh file: .stl (binary), .ply, .obj, .3mf or .glb",
    )
    o.add_argument("--ascii", action="store_true", help="write ASCII STL instead of binary")
    o.add_argument("--report", metavar="FILE.json", help="write the JSON report here")
    o.add_argument("--json", action="store_true", help="print the JSON report on stdout")
    o.add_argument(
        "--keep-islands",
        action="store_true",
        help="keep solid pieces not connected to the main body",
    )
    o.add_argument(
        "--mesher", choices=tuple(MESHERS), help="marching-cubes backend (default: by device)"
    )
    o.add_argument(
        "--region-size",
        type=float,
        nargs="+",
        metavar="MM",
        help="regions of the report's porosity_regions: one value or x y z (default: two cells)",
    )
    o.add_argument(
        "--correct",
        action="store_true",
        help="re-calibrate per region until each is within 0.005 of its target",
    )
    o.add_argument("-q", "--quiet", action="store_true", help="no progress or summary")
    t = p.add_argument_group("scale (tiled, out-of-core generation; binary STL only)")
    t.add_argument(
        "--max-memory",
        type=float,
        metavar="GB",
        help="bound memory: bricks sized to fit (tiling is automatic when the grid "
        "would not fit the machine)",
    )
    t.add_argument(
        "--devices",
        metavar="LIST",
        help="spread bricks over devices: 'all' CUDA devices or e.g. cuda:0,cuda:1",
    )
    t.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run bricks on a Dask cluster: tcp://host:port, or local[:N] for a "
        "local cluster of N workers (the 'dask' extra)",
    )
    from scaffold.cli.bionic import add_hex_mesh_arguments

    add_hex_mesh_arguments(p)


def check_mesh_and_report_paths(output, report, *, inputs=()) -> None:
    """Refuse before any work a mesh or report file that cannot be written whole (missing
    folder, a folder in its place, a read-only file), the two of one name, or either naming an
    input file."""
    from scaffold.io.files import check_writable

    written = {}
    for path in (output, report):
        if path is not None:
            check_writable(path)
            written.setdefault(Path(path).resolve(), []).append(path)
    if any(len(names) > 1 for names in written.values()):
        raise ValueError(
            f"the report and the mesh would both be written to {report}; give --report another name"
        )
    for source in inputs:
        if source is not None and Path(source).resolve() in written:
            raise ValueError(f"the output {source} is also an input; give the output another name")


def _region(args):
    from scaffold.generation.generate import check_region_size

    region = args.region_size
    if region is None:
        return None
    if len(region) not in (1, 3):
        raise ValueError(f"--region-size takes one value or three (x y z), got {len(region)}")
    try:
        return check_region_size(region[0] if len(region) == 1 else tuple(region))
    except ValueError:
        raise ValueError(
            f"--region-size {' '.join(f'{r:g}' for r in region)}: each size must be a positive "
            "number of mm"
        ) from None


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM handled as Ctrl-C for the block: temporary files are removed on the way out."""

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _needs_tiling(args, grid) -> bool:
    from scaffold.generation.generate import BYTES_PER_NODE
    from scaffold.runtime.device import available_memory_bytes

    if args.max_memory is not None or args.scheduler or args.devices:
        return True
    return grid.nodes * BYTES_PER_NODE > available_memory_bytes()


def run(args) -> int:
    from scaffold.runtime.device import thread_limit

    with _sigterm_as_interrupt(), thread_limit(args.threads) as threads:
        if getattr(args, "hex_mesh", None):
            from scaffold.cli.bionic import run_hex_mesh

            return run_hex_mesh(args)
        return _run(args, threads)


def _run(args, threads: dict) -> int:
    from scaffold.generation.generate import check_cell_fits
    from scaffold.io.files import json_text, output_set
    from scaffold.io.mesh import exporter_for

    exporter_for(args.output, ascii_stl=args.ascii)
    check_mesh_and_report_paths(
        args.output,
        args.report,
        inputs=[args.domain]
        + [t for t in (args.porosity, *args.cell_size) if Path(t).suffix.lower() in MAP_SUFFIXES],
    )
    region_size = _region(args)
    lattice, domain, grid = design_from_args(args)
    check_cell_fits(lattice, domain)
    with output_set() as outputs:
        if _needs_tiling(args, grid):
            from scaffold.cli.tiled import run_tiled

            report = run_tiled(
                args, lattice, domain, grid, region_size=region_size, outputs=outputs
            )
            out = Path(args.output)
        else:
            report, out = _untiled(args, lattice, domain, grid, region_size, outputs)
        report["threads"] = threads
        if args.report:
            with outputs.open(args.report, "w") as fh:
                fh.write(json_text(report))
    if args.json:
        print(json.dumps(report, indent=2))
    elif not args.quiet:
        print(summary(report, out, args.report))
    return 0


def _untiled(args, lattice, domain, grid, region_size, outputs):
    """Generate in memory and add the mesh to ``outputs``; returns (report, mesh path)."""
    from scaffold.api.functions import generate
    from scaffold.io.mesh import export_mesh

    step, close = stage_progress(4, quiet=args.quiet)
    try:
        result = generate(
            surface=lattice.surface,
            kind=lattice.kind,
            porosity=lattice.porosity,
            cell_size=lattice.cell_size,
            terms=lattice.terms,
            blend=lattice.blend,
            fractal=lattice.fractal,
            domain=domain,
            grid=grid,
            device=args.device,
            keep_islands=args.keep_islands,
            mesher=args.mesher,
            region_size=region_size,
            correct=args.correct,
            progress=step,
        )
    finally:
        close()
    if not result.report["watertight"]:
        raise ValueError("the mesh is not watertight; nothing was written (try a finer --voxel)")
    out = export_mesh(result.mesh, args.output, ascii_stl=args.ascii, outputs=outputs)
    return result.report, out
