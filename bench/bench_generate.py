"""End-to-end ``generate`` against a hand-written numpy + scikit-image + trimesh baseline.

Both do the same job at the same grid: a gyroid network at porosity 0.7, cell 2.5 mm, in a box,
closed, written as binary STL. The baseline evaluates the field with NumPy, takes the level as a
quantile of the grid's values, meshes with scikit-image and writes with trimesh. With
``--checked`` a second baseline also does the rest of our job the library way: loose pieces and
closed pores found with SciPy's labelling, and trimesh's watertight / winding / Euler / body /
area / volume checks. Warp's module cache is warmed first; each timing is the best of
``--repeat`` runs (the checked baseline: one run).

    python bench/bench_generate.py --nodes 128 200 --repeat 2
    python bench/bench_generate.py --domain-cost --nodes 256 --repeat 1   # issue 21: STL domain
    python bench/bench_generate.py --fresh --hide-vtk --nodes 128 320 512  # issue 21: plain install
    python bench/bench_generate.py --stages --nodes 320 512 --repeat 2   # issue 21: per stage

``--stages`` times each of our stages against the fastest library doing that stage on the same
input in the same process (the field with NumPy and its level as a quantile; loose pieces and
closed pores with SciPy's labelling; marching cubes with scikit-image and VTK's flying edges on
our field; trimesh's watertight / winding / Euler / body / area / volume on our mesh; trimesh's
STL export of our mesh).

``--fresh`` runs every case in a fresh interpreter (wall time with imports and start-up, CPU
time, peak RSS); ``--hide-vtk`` makes VTK unimportable in the runs, as on a plain ``pip install``
without the ``fast`` extra; ``--mesher`` times another marching-cubes backend for ours.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def baseline(
    nodes: int,
    out: Path,
    size: float = 10.0,
    cell: float = 2.5,
    porosity: float = 0.7,
    checked: bool = False,
    shape: str = "box",
):
    import trimesh
    from skimage.measure import marching_cubes

    h = size / (nodes - 3)
    x = -h + h * np.arange(nodes, dtype=np.float32)
    q = (2 * np.pi / cell) * x
    s, c = np.sin(q), np.cos(q)
    # phi[z, y, x] = sin x cos y + sin y cos z + sin z cos x
    phi = s[None, None, :] * c[None, :, None] + s[None, :, None] * c[:, None, None]
    phi = phi + s[:, None, None] * c[None, None, :]
    half = size / 2
    d = np.abs(x - half) - half
    if shape == "cylinder":  # axis along z, diameter and height ``size``
        r = np.hypot((x - half)[None, :, None], (x - half)[None, None, :]) - half
        sdf = np.maximum(r, d[:, None, None])
    else:
        sdf = np.maximum(np.maximum(d[:, None, None], d[None, :, None]), d[None, None, :])
    level = np.quantile(phi[sdf <= 0], 1 - porosity)
    field = np.maximum(phi - level, sdf * (2 * np.pi / cell))
    if checked:  # the same job as ours: loose pieces removed, closed pores filled
        from scipy import ndimage

        solid = field <= 0
        labels, n = ndimage.label(solid)
        if n > 1:
            keep = np.argmax(np.bincount(labels.ravel())[1:]) + 1
            field[solid & (labels != keep)] = np.float32(1.0)
        labels, n = ndimage.label(field > 0)
        outside = np.unique(labels[[0, -1]]).tolist() + np.unique(labels[:, [0, -1]]).tolist()
        outside += np.unique(labels[:, :, [0, -1]]).tolist()
        closed = ~np.isin(labels, outside) & (labels > 0)
        field[closed] = np.float32(-1.0)
    verts, faces, _, _ = marching_cubes(field, 0.0, spacing=(h, h, h), allow_degenerate=False)
    mesh = trimesh.Trimesh(verts[:, ::-1] - h, faces, process=False)
    if checked:  # ...and checked: watertight, Euler number, bodies, area, volume
        _ = (mesh.is_watertight, mesh.is_winding_consistent, mesh.euler_number)
        _ = (mesh.body_count, mesh.area, mesh.volume)
    mesh.export(out)
    return len(faces)


def ours(
    nodes: int,
    out: Path,
    size: float = 10.0,
    cell: float = 2.5,
    porosity: float = 0.7,
    mesher: str | None = None,
):
    from scaffold.design.specs import Domain, Grid, Lattice
    from scaffold.generation.generate import generate
    from scaffold.io.mesh import export_mesh

    domain = Domain.box(size, size, size)
    grid = Grid.covering(domain, voxel=size / (nodes - 3))
    lattice = Lattice(surface="gyroid", porosity=porosity, cell_size=cell)
    result = generate(lattice, domain, grid, mesher=mesher)
    t = time.perf_counter()
    export_mesh(result.mesh, out)
    stages = {**result.report["timings_s"], "write": time.perf_counter() - t}
    return len(result.mesh.faces), stages, result.report


def best(fn, repeat):
    times, value = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - t)
    return min(times), value


_CHILD = """
import json, sys, time
{hide}t = time.perf_counter()
c = time.process_time()
{body}
wall = time.perf_counter() - t
cpu = time.process_time() - c
peak = next(int(l.split()[1]) * 1024 for l in open('/proc/self/status') if l.startswith('VmHWM'))
print(json.dumps({{"wall_s": wall, "cpu_s": cpu, "peak_rss_bytes": peak, "extra": extra}}))
"""

HIDE_VTK = "sys.modules['vtkmodules'] = None\nsys.modules['vtk'] = None\n"
"""Makes VTK unimportable in a run (``import vtkmodules`` raises, ``find_spec`` gives None)."""


def _child(body: str, hide_vtk: bool = False) -> dict:
    """Run ``body`` in a fresh interpreter; its wall time (imports included), CPU time, peak
    RSS and ``extra`` (a dict it sets)."""
    import json
    import subprocess
    import sys

    code = _CHILD.format(body=body, hide=HIDE_VTK if hide_vtk else "")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(proc.stderr[-2000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def domain_cost(nodes: list[int], repeat: int) -> None:
    """An STL domain (a 10 mm cylinder of 1,024 triangles) against the same analytic cylinder
    and the naive script, each in a fresh process, best of ``repeat``."""
    import trimesh

    tmp = Path(tempfile.mkdtemp())
    stl = tmp / "cylinder.stl"
    m = trimesh.creation.cylinder(radius=5.0, height=10.0, sections=256)
    m.apply_translation((5.0, 5.0, 5.0))
    m.export(stl)
    assert len(m.faces) == 1024
    src = str(Path(__file__).resolve().parent)

    def ours(domain_args: list[str], n: int) -> str:
        args = ["generate", *domain_args, "--grid", str(n), "-o", str(tmp / "o.stl"),
                "--report", str(tmp / "o.json"), "-q"]  # fmt: skip
        return (
            "from pathlib import Path\n"
            "from scaffold.cli import main\n"
            f"assert main({args!r}) == 0\n"
            f"extra = json.load(open({str(tmp / 'o.json')!r}))\n"
            "extra = {k: extra[k] for k in ('timings_s', 'triangles', 'porosity_voxel', "
            "'watertight', 'bodies')}\n"
            "import scaffold\n"
            "extra['code'] = str(Path(scaffold.__file__).parent.parent)"
        )

    def naive(n: int) -> str:
        out = str(tmp / "b.stl")
        return (
            f"sys.path.insert(0, {src!r})\n"
            "from pathlib import Path\n"
            "from bench_generate import baseline\n"
            f"extra = {{'triangles': baseline({n}, Path({out!r}), shape='cylinder')}}"
        )

    cases = {
        "analytic cylinder": lambda n: ours(["--cylinder", "10", "10"], n),
        "STL cylinder (1,024 triangles)": lambda n: ours(["--domain", str(stl)], n),
        "naive script (analytic cylinder)": naive,
    }
    import os

    print(f"code: {os.getcwd()} (the package imported from the working directory)")
    print("| nodes | case | wall s (fresh process) | CPU s | peak RSS GB | load | triangles | "
          "porosity | our stages s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for n in nodes:
        for name, body in cases.items():
            runs = []
            for _ in range(repeat):
                runs.append((_child(body(n)), os.getloadavg()[0]))
            best, load = min(runs, key=lambda r: r[0]["wall_s"])
            extra = best["extra"]
            st = extra.get("timings_s")
            st = ", ".join(f"{k} {v:.2f}" for k, v in st.items()) if st else ""
            porosity = extra.get("porosity_voxel")
            print(
                f"| {n}^3 | {name} | {best['wall_s']:.2f} | {best['cpu_s']:.2f} | "
                f"{best['peak_rss_bytes'] / 1e9:.2f} | {load:.1f} | {extra['triangles']:,} | "
                f"{'' if porosity is None else f'{porosity:.4f}'} | {st} |",
                flush=True,
            )


def fresh(nodes: list[int], repeat: int, *, hide_vtk: bool, mesher: str | None) -> None:
    """Ours and the naive script, each case in a fresh process (best of ``repeat`` by wall
    time), with CPU time, peak RSS and our stages."""
    import os

    tmp = Path(tempfile.mkdtemp())
    src = str(Path(__file__).resolve().parent)
    head = f"sys.path.insert(0, {src!r})\nfrom pathlib import Path\nfrom bench_generate import "

    def body(n: int, naive: bool) -> str:
        if naive:
            out = str(tmp / "b.stl")
            return head + f"baseline\nextra = {{'triangles': baseline({n}, Path({out!r}))}}"
        return head + (
            f"ours\nf, st, rep = ours({n}, Path({str(tmp / 'o.stl')!r}), mesher={mesher!r})\n"
            "extra = {'triangles': f, 'stages': st, 'mesher': rep['mesher'], "
            "'watertight': rep['watertight'], 'volume': rep['solid_volume_mm3'], "
            "'porosity': rep['porosity_voxel']}"
        )

    _child(body(48, False), hide_vtk)  # warm Warp's kernel cache
    print("| nodes | run | wall s | CPU s | peak RSS GB | ratio (naive / ours, wall) | triangles "
          "| our stages s | load avg |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for n in nodes:
        rows = {}
        for naive in (True, False):
            runs = [_child(body(n, naive), hide_vtk) for _ in range(repeat)]
            rows[naive] = min(runs, key=lambda r: r["wall_s"])
        for naive in (True, False):
            r = rows[naive]
            x = r["extra"]
            name = "naive script" if naive else f"generate ({x['mesher']})"
            ratio = "" if naive else f"{rows[True]['wall_s'] / r['wall_s']:.2f}x"
            st = ", ".join(f"{k} {v:.2f}" for k, v in x.get("stages", {}).items())
            if not naive:
                st += f"; watertight {x['watertight']}, volume {x['volume']:.4f} mm3"
            print(
                f"| {n}^3 | {name} | {r['wall_s']:.2f} | {r['cpu_s']:.2f} | "
                f"{r['peak_rss_bytes'] / 1e9:.2f} | {ratio} | {x['triangles']:,} | {st} | "
                f"{os.getloadavg()[0]:.2f} |"
            )


def _library_stages(
    nodes: int,
    field: np.ndarray,
    mesh,
    tmp: Path,
    size: float = 10.0,
    cell: float = 2.5,
    porosity: float = 0.7,
) -> dict[str, dict[str, float]]:
    """Per stage, the seconds of each library doing it (see ``--stages``): the field and its
    level with NumPy; the cleanup's labels with SciPy on ``field``; marching cubes of
    ``field`` with scikit-image and VTK; trimesh's checks and STL export of ``mesh``."""
    import trimesh
    from scipy import ndimage
    from skimage.measure import marching_cubes

    out: dict[str, dict[str, float]] = {}

    def timed(stage, name, fn):
        t = time.perf_counter()
        fn()
        out.setdefault(stage, {})[name] = time.perf_counter() - t

    def numpy_field():
        h = size / (nodes - 3)
        x = -h + h * np.arange(nodes, dtype=np.float32)
        q = (2 * np.pi / cell) * x
        s, c = np.sin(q), np.cos(q)
        phi = s[None, None, :] * c[None, :, None] + s[None, :, None] * c[:, None, None]
        phi += s[:, None, None] * c[None, None, :]
        d = np.abs(x - size / 2) - size / 2
        sdf = np.maximum(np.maximum(d[:, None, None], d[None, :, None]), d[None, None, :])
        level = np.quantile(phi[sdf <= 0], 1 - porosity)
        np.maximum(phi - level, sdf * (2 * np.pi / cell))

    def scipy_cleanup():  # both phases labelled, as our islands stage does
        ndimage.label(field <= 0)
        ndimage.label(field > 0)

    timed("field", "NumPy (separable, level as a quantile)", numpy_field)
    timed("islands", "SciPy ndimage.label, solid and void", scipy_cleanup)
    timed("mesh", "scikit-image marching_cubes", lambda: marching_cubes(field, 0.0))
    from scaffold.meshing.marching_cubes import MESHERS, vtk_available

    if vtk_available():  # flying edges on all cores, triangles out as arrays
        timed("mesh", "VTK vtkFlyingEdges3D", lambda: MESHERS["vtk"](field))

    def trimesh_checks():
        m = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        _ = (m.is_watertight, m.is_winding_consistent, m.euler_number, m.body_count)
        _ = (m.area, m.volume)

    timed("measure", "trimesh checks (watertight, winding, Euler, bodies, area, volume)",
          trimesh_checks)  # fmt: skip
    timed("write", "trimesh STL export",
          lambda: trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(
              tmp / "t.stl"))  # fmt: skip
    return out


def per_stage(nodes: list[int], repeat: int) -> None:
    """Each of our stages (best of ``repeat`` whole runs) against the fastest library doing it
    (best of ``repeat``), in this process, on the same input."""
    from scaffold.design.specs import Domain, Grid, Lattice
    from scaffold.fields.solid import solid_field
    from scaffold.generation.generate import generate
    from scaffold.io.mesh import export_mesh

    tmp = Path(tempfile.mkdtemp())
    print("| nodes | stage | ours s | fastest library s (which) | ours / fastest | others s |")
    print("|---|---|---|---|---|---|")
    for n in nodes:
        domain = Domain.box(10.0, 10.0, 10.0)
        grid = Grid.covering(domain, voxel=10.0 / (n - 3))
        lattice = Lattice(surface="gyroid", porosity=0.7, cell_size=2.5)
        our: dict[str, float] = {}
        for _ in range(repeat):
            result = generate(lattice, domain, grid)
            t = time.perf_counter()
            export_mesh(result.mesh, tmp / "o.stl")
            st = {**result.report["timings_s"], "write": time.perf_counter() - t}
            our = {k: min(v, our.get(k, v)) for k, v in st.items()}
        field = solid_field(lattice, domain, grid, level=result.report["level"]).numpy()
        lib: dict[str, dict[str, float]] = {}
        for _ in range(repeat):
            for stage, runs in _library_stages(n, field, result.mesh, tmp).items():
                for name, sec in runs.items():
                    lib.setdefault(stage, {})[name] = min(sec, lib.get(stage, {}).get(name, sec))
        del field, result
        for stage in ("field", "islands", "mesh", "measure", "write"):
            runs = lib[stage]
            name = min(runs, key=runs.get)
            others = "; ".join(f"{k} {v:.2f}" for k, v in runs.items() if k != name)
            print(f"| {n}^3 | {stage} | {our[stage]:.2f} | {runs[name]:.2f} ({name}) | "
                  f"{our[stage] / runs[name]:.2f} | {others} |", flush=True)  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--nodes", type=int, nargs="+", default=[128, 200])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument(
        "--domain-cost",
        action="store_true",
        help="an STL domain against the same analytic domain and the naive script (issue 21)",
    )
    ap.add_argument(
        "--checked",
        action="store_true",
        help="also time a baseline doing our whole job: SciPy cleanup and trimesh's checks",
    )
    ap.add_argument(
        "--fresh",
        action="store_true",
        help="each case in a fresh process: wall (imports included), CPU time, peak RSS",
    )
    ap.add_argument(
        "--hide-vtk", action="store_true", help="VTK unimportable, as on a plain install"
    )
    ap.add_argument("--mesher", default=None, help="marching-cubes backend for ours")
    ap.add_argument(
        "--stages",
        action="store_true",
        help="each of our stages against the fastest library doing it, same input (issue 21)",
    )
    args = ap.parse_args()
    if args.hide_vtk:
        import sys

        sys.modules["vtkmodules"] = sys.modules["vtk"] = None

    import warp as wp

    import scaffold

    if args.fresh:
        print(
            f"# generate vs naive, fresh processes — {platform.processor() or platform.machine()}"
            f", warp {wp.__version__}, warp-scaffold {scaffold.__version__}, "
            f"{'VTK hidden, ' if args.hide_vtk else ''}{time.strftime('%Y-%m-%d')}"
        )
        fresh(args.nodes, args.repeat, hide_vtk=args.hide_vtk, mesher=args.mesher)
        return
    ours(48, Path(tempfile.mkdtemp()) / "warm.stl", mesher=args.mesher)  # warm Warp's cache
    if args.stages:
        print(
            f"# generate per stage vs libraries — {platform.processor() or platform.machine()}, "
            f"warp {wp.__version__}, warp-scaffold {scaffold.__version__}, "
            f"{time.strftime('%Y-%m-%d')}"
        )
        per_stage(args.nodes, args.repeat)
        return
    if args.domain_cost:
        print(
            "# STL domain vs analytic domain vs naive — "
            f"{platform.processor() or platform.machine()}, "
            f"warp {wp.__version__}, warp-scaffold {scaffold.__version__}, "
            f"{time.strftime('%Y-%m-%d')}"
        )
        domain_cost(args.nodes, args.repeat)
        return
    print(
        f"# generate vs baseline — {platform.processor() or platform.machine()}, "
        f"warp {wp.__version__}, warp-scaffold {scaffold.__version__}, "
        f"{time.strftime('%Y-%m-%d')}"
    )
    print(
        "| nodes | baseline s | generate s | ratio | triangles (ours / baseline) | our stages s |"
    )
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.nodes:
            tb, fb = best(lambda n=n: baseline(n, Path(tmp) / "b.stl"), args.repeat)
            to, (fo, stages, _) = best(
                lambda n=n: ours(n, Path(tmp) / "o.stl", mesher=args.mesher), args.repeat
            )
            st = ", ".join(f"{k} {v:.2f}" for k, v in stages.items())
            print(f"| {n}^3 | {tb:.2f} | {to:.2f} | {tb / to:.2f}x | {fo:,} / {fb:,} | {st} |")
            if args.checked:
                tc, fc = best(lambda n=n: baseline(n, Path(tmp) / "c.stl", checked=True), 1)
                print(
                    f"| {n}^3, baseline with cleanup and trimesh checks | {tc:.2f} | {to:.2f} | "
                    f"{tc / to:.2f}x | {fo:,} / {fc:,} | |"
                )


if __name__ == "__main__":
    main()
