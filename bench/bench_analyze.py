"""Benchmark of ``scaffold analyze`` on big scans: brick-wise, from a folder of TIFF slices.

The volume is the shrew micro-CT (``scaffold/data/shrew``, 115 x 114 x 114, 4.1 um) mirror-tiled
to N^3 voxels: real trabecular structure at its real voxel scale (Tb.Th ~15 voxels, Tb.Sp ~40).
Every case runs in its own child process, so each peak resident memory (``ru_maxrss``) is its
own, input included; Warp's kernel cache is warmed first (a small run).

Cases:

* ``tiff`` -- what a user runs: ``scaffold analyze SLICES/ --max-memory M`` on the volume
  written as a folder of N uint8 TIFF slices (read lazily, slab by slab), everything the
  command computes (segmentation, BV/TV, MTPT, TN, Euler, components, pore connectivity, BS/BV,
  DA, local thickness of bone and pores, GLCM on every slice, profiles, porosity maps);
* ``whole`` -- the same analysis of the volume held in memory as one brick (no budget), the
  whole-volume path;
* ``porespy`` -- the pair an outside user would reach for: ``porespy.filters.local_thickness``
  of bone and of pores (its default, integer radii) plus ``skimage.measure.euler_number``;
* ``plain`` -- the quick script with SciPy / scikit-image alone: Otsu, BV/TV, Euler,
  ``ndimage.label``, marching-cubes BS, and "2 x mean EDT on its ridge" as a thickness proxy
  (not a local thickness).

Usage: ``python bench/bench_analyze.py --size 512 --max-memory 1.5 [--device cuda]
[--only tiff whole] [--json out.json]``; prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHREW = ROOT / "scaffold/data/shrew/shrew_trabecular_4.1um.tif"
VOXEL_MM = 0.0041


def phantom(n: int) -> tuple[np.ndarray, tuple[float, float, float]]:
    """The shrew scan mirror-tiled to ``n^3`` (uint8 0/255) and its voxel size (mm)."""
    import tifffile

    data = tifffile.imread(SHREW)
    reps = [int(np.ceil(n / s)) for s in data.shape]
    tiles = data
    for axis, r in enumerate(reps):
        parts = [tiles if i % 2 == 0 else np.flip(tiles, axis) for i in range(r)]
        tiles = np.concatenate(parts, axis=axis)
    return np.ascontiguousarray(tiles[:n, :n, :n]), (VOXEL_MM,) * 3


def write_slices(n: int, folder: Path) -> Path:
    """The phantom as ``folder/slice0000.tif`` ... (one uint8 TIFF per slice), written once."""
    import tifffile

    folder.mkdir(parents=True, exist_ok=True)
    if len(list(folder.glob("slice*.tif"))) != n:
        data, _ = phantom(n)
        for z in range(n):
            tifffile.imwrite(folder / f"slice{z:04d}.tif", data[z])
    return folder


def _values(r: dict) -> dict:
    keys = ("bv_tv", "euler_number", "bone_components", "tb_th_mm", "tb_sp_mm", "bs_bv_per_mm")
    return {k: r.get(k) for k in keys}


def case_tiff(n, opts):
    folder = write_slices(n, Path(opts["tmp"]) / f"slices{n}")
    report = Path(opts["tmp"]) / f"report{n}.json"
    cmd = [
        sys.executable, "-m", "scaffold", "analyze", str(folder),
        "--voxel-size", str(VOXEL_MM), "--window", "0.1", "--map-stride", "4",
        "--porosity-map", str(Path(opts["tmp"]) / f"map{n}.npz"),
        "--device", opts["device"], "--report", str(report), "-q",
    ]  # fmt: skip
    if opts["max_memory"]:
        cmd += ["--max-memory", str(opts["max_memory"])]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    seconds = time.perf_counter() - t0
    r = json.loads(report.read_text())
    return {
        "seconds": seconds,
        "stages_s": r["timings_s"],
        "bricks": r["bricks"],
        "thickness_bricks": r.get("thickness_bricks"),
        "values": _values(r),
        "rss_includes": "the scaffold analyze process (its child)",
    }


def case_whole(n, opts):
    from scaffold.imaging import thickness
    from scaffold.imaging.analysis import AnalysisOptions, analyze
    from scaffold.imaging.volume import Volume

    thickness.PAINT_ON_DEVICE = opts.get("paint", "device") == "device"
    data, vox = phantom(n)
    t0 = time.perf_counter()
    a = analyze(
        Volume(data=data, voxel_size_mm=vox),
        AnalysisOptions(window_mm=0.1, map_stride=4, device=opts["device"]),
        max_memory=1e15,
    )
    return {
        "seconds": time.perf_counter() - t0,
        "stages_s": a.report["timings_s"],
        "bricks": a.report["bricks"],
        "values": _values(a.report),
    }


def case_porespy(n, opts):
    import porespy
    from skimage.measure import euler_number

    data, vox = phantom(n)
    bone = data > 127
    t0 = time.perf_counter()
    stages = {}
    t = time.perf_counter()
    chi = int(euler_number(np.pad(bone, 1), connectivity=3))
    stages["euler"] = time.perf_counter() - t
    values = {"bv_tv": float(bone.mean()), "euler_number": chi}
    for name, phase in (("tb_th_mm", bone), ("tb_sp_mm", ~bone)):
        t = time.perf_counter()
        lt = porespy.filters.local_thickness(phase)
        values[name] = float(2 * lt[phase].mean() * vox[0])  # porespy gives radii in voxels
        stages[name] = time.perf_counter() - t
        del lt
    return {"seconds": time.perf_counter() - t0, "stages_s": stages, "values": values}


def case_plain(n, opts):
    from scipy import ndimage
    from skimage.filters import threshold_otsu
    from skimage.measure import euler_number, marching_cubes, mesh_surface_area

    data, vox = phantom(n)
    stages = {}
    t0 = time.perf_counter()
    bone = data > threshold_otsu(data)
    chi = int(euler_number(bone, connectivity=3))
    ndimage.label(bone, structure=np.ones((3, 3, 3)))
    stages["segment + topology"] = time.perf_counter() - t0
    t = time.perf_counter()
    verts, faces, _, _ = marching_cubes(bone.astype(np.float32), 0.5, spacing=vox)
    bs = mesh_surface_area(verts, faces)
    del verts, faces
    stages["surface"] = time.perf_counter() - t
    t = time.perf_counter()
    proxies = []
    for phase in (bone, ~bone):
        d = ndimage.distance_transform_edt(phase, sampling=vox).astype(np.float32)
        ridge = (d > 0) & (d >= ndimage.maximum_filter(d, size=3))
        proxies.append(2 * float(d[ridge].mean()))
        del d, ridge
    stages["edt proxy"] = time.perf_counter() - t
    return {
        "seconds": time.perf_counter() - t0,
        "stages_s": stages,
        "values": {
            "bv_tv": float(bone.mean()),
            "euler_number": chi,
            "bs_mm2": float(bs),
            "edt_proxy_tb_th_mm": proxies[0],
            "edt_proxy_tb_sp_mm": proxies[1],
        },
    }


CASES = {"tiff": case_tiff, "whole": case_whole, "porespy": case_porespy, "plain": case_plain}


def worker(name: str, n: int, opts: dict) -> None:
    out = CASES[name](n, opts)
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # the tiff case's command
    out["peak_rss_gb"] = max(own, child) * 1024 / 1e9
    print("RESULT " + json.dumps(out))


def run_case(name: str, n: int, opts: dict, timeout: int) -> dict:
    """One case in a child process: its result, with the peak RSS of its largest process."""
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(
            [sys.executable, __file__, "--worker", name, "--size", str(n),
             "--opts", json.dumps(opts)],
            capture_output=True, text=True, timeout=timeout, check=False,
        )  # fmt: skip
    except subprocess.TimeoutExpired:
        return {"case": name, "size": n, "error": f"timed out after {timeout} s"}
    wall = time.perf_counter() - t0
    lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if proc.returncode or not lines:
        return {"case": name, "size": n, "error": proc.stderr.strip()[-600:]}
    out = json.loads(lines[-1][len("RESULT ") :])
    out.update(case=name, size=n, wall_s=wall)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, nargs="+", default=[512])
    p.add_argument("--max-memory", type=float, default=1.5, help="GB, the tiff case's budget")
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--paint", choices=["device", "host"], default="device",
        help="on CUDA, paint the spheres on the GPU or with the host's sorted painter (whole)",
    )  # fmt: skip
    p.add_argument("--timeout", type=int, default=3600)
    p.add_argument("--json", help="write all results here")
    p.add_argument("--only", nargs="+", choices=list(CASES), help="run only these cases")
    p.add_argument("--tmp", help="folder for the TIFF slices (default a temporary one)")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--opts", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        worker(args.worker, args.size[0], json.loads(args.opts))
        return
    import warp

    from scaffold import __version__

    tmp = args.tmp or tempfile.mkdtemp(prefix="bench-analyze-")
    opts = {"tmp": tmp, "max_memory": args.max_memory, "device": args.device,
            "paint": args.paint}  # fmt: skip
    run_case("whole", 64, opts, args.timeout)  # warm Warp's kernel cache
    results = []
    for n in args.size:
        for name in args.only or list(CASES):
            r = run_case(name, n, opts, args.timeout)
            results.append(r)
            print(json.dumps(r), file=sys.stderr, flush=True)
    meta = {
        "date": str(date.today()),
        "python": platform.python_version(),
        "warp": warp.config.version,
        "numpy": np.__version__,
        "warp-scaffold": __version__,
        "machine": platform.machine(),
        "device": args.device,
        "max_memory_gb": args.max_memory,
    }
    print("| case | voxels | bricks | time [s] | peak RSS [GB] | BV/TV | Euler | Tb.Th [um] | "
          "Tb.Sp [um] |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        if "error" in r:
            print(f"| {r['case']} | {r['size']}^3 | | error: {r['error'][:80]} | | | | | |")
            continue
        v = r["values"]
        th = v.get("tb_th_mm") or v.get("edt_proxy_tb_th_mm")
        sp = v.get("tb_sp_mm") or v.get("edt_proxy_tb_sp_mm")
        print(
            f"| {r['case']} | {r['size']}^3 | {r.get('bricks', '')} | {r['seconds']:.1f} | "
            f"{r['peak_rss_gb']:.2f} | {v['bv_tv']:.5f} | {v['euler_number']} | "
            f"{th * 1000:.1f} | {sp * 1000:.1f} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"meta": meta, "results": results}, indent=2))


if __name__ == "__main__":
    main()
