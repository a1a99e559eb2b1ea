"""Benchmark of the exact Euclidean distance transform: Warp kernels against SciPy and ``edt``.

The volume is the shrew micro-CT (114 x 114 x 115, 4.1 um) mirror-tiled to N^3 and thresholded
at Otsu; the transform is the distance from every voxel to the nearest bone voxel (the pore
phase's distance map, what Tb.Sp needs), with the scan's voxel size.

Cases, each in its own child process (so that each peak resident memory, ``ru_maxrss``, is its
own; every child imports the same libraries and builds the same input, and the ``inputs`` case
does only that, the baseline to subtract):

* ``warp`` -- :func:`scaffold.imaging.distance.distance_transform_sq` on ``--device`` (its
  kernels warmed first on a small crop, in the same process, so no compile is timed);
  ``seconds`` from a ``wp.array`` on the device to the result on it (synchronised), and
  ``host_seconds`` from the NumPy mask to the result back as NumPy (the same on the CPU);
* ``scipy`` -- :func:`scipy.ndimage.distance_transform_edt` of the pores (one thread);
* ``edt`` / ``edt-1`` -- seung-lab's ``edt.edtsq`` on every core / on one.

Each result is saved (squared distances, float32) and compared with SciPy's afterwards.

Usage: ``python bench/bench_distance.py [--size 256 512] [--device cpu|cuda]``; prints a
Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SCAN = ROOT / "scaffold/data/shrew/shrew_trabecular_4.1um.tif"
VOXEL_MM = (0.0041, 0.0041, 0.0041)


def phantom(n: int) -> np.ndarray:
    """The shrew scan mirror-tiled to ``n^3``, thresholded at Otsu: (n, n, n) bool, bone True."""
    import tifffile
    from skimage.filters import threshold_otsu

    data = tifffile.imread(SCAN)
    level = threshold_otsu(data)
    pad = [(0, max(n - s, 0)) for s in data.shape]
    tiled = np.pad(data, pad, mode="symmetric")[:n, :n, :n]  # mirror tiles, as a flip would
    return np.ascontiguousarray(tiled > level)


def cores() -> int:
    return len(os.sched_getaffinity(0))


def case_inputs(bone, device):
    return {"seconds": 0.0}, None


def case_warp(bone, device):
    from scaffold.imaging.distance import distance_transform_sq
    from scaffold.runtime.device import resolve_device, warp

    wp = warp()
    dev = resolve_device(device)
    distance_transform_sq(bone[:32, :32, :32], VOXEL_MM, device=dev)  # compile / load kernels
    wp.synchronize_device(dev)
    feats = wp.array(bone.view(np.uint8), dtype=wp.uint8, device=dev, copy=dev != "cpu")
    out = wp.empty(bone.shape, dtype=wp.float32, device=dev)
    wp.synchronize_device(dev)
    t = time.perf_counter()
    distance_transform_sq(feats, VOXEL_MM, out=out)
    wp.synchronize_device(dev)
    seconds = time.perf_counter() - t
    del feats, out
    t = time.perf_counter()
    sq = distance_transform_sq(bone, VOXEL_MM, device=dev).numpy()
    host_seconds = time.perf_counter() - t
    extra = {"host_seconds": host_seconds, "device": dev}
    if dev != "cpu" and wp.is_mempool_enabled(dev):
        extra["device_peak_gb"] = wp.get_mempool_used_mem_high(dev) / 1e9
    return {"seconds": seconds, **extra}, sq


def case_scipy(bone, device):
    from scipy import ndimage

    t = time.perf_counter()
    d = ndimage.distance_transform_edt(~bone, sampling=VOXEL_MM)
    seconds = time.perf_counter() - t
    return {"seconds": seconds}, d


def _edt(bone, threads):
    import edt

    pores = ~bone
    t = time.perf_counter()
    sq = edt.edtsq(pores, anisotropy=VOXEL_MM, black_border=False, parallel=threads)
    return {"seconds": time.perf_counter() - t, "threads": threads}, sq


CASES = {
    "inputs": case_inputs,
    "warp": case_warp,
    "scipy": case_scipy,
    "edt": lambda bone, device: _edt(bone, cores()),
    "edt-1": lambda bone, device: _edt(bone, 1),
}


def worker(name: str, n: int, device: str, save: str) -> None:
    import edt  # noqa: F401  (every child imports the same libraries)
    import scipy.ndimage  # noqa: F401

    from scaffold.runtime.device import warp

    warp()
    bone = phantom(n)
    result, values = CASES[name](bone, device)
    result["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    if values is not None:
        if name == "scipy":
            values = np.square(values, out=values).astype(np.float32)
        np.save(save, values)
    result["bone_fraction"] = float(bone.mean())
    print(json.dumps(result))


def run_case(name: str, n: int, device: str, save: str, timeout: int) -> dict:
    cmd = [sys.executable, __file__, "--worker", name, "--size", str(n), "--device", device]
    try:
        proc = subprocess.run(
            [*cmd, "--save", save], capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return {"case": name, "error": f"over {timeout} s"}
    if proc.returncode != 0:
        return {"case": name, "error": (proc.stderr.strip().splitlines() or ["?"])[-1]}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["case"] = name
    return out


def compare(path: str, ref_path: str) -> str:
    """Largest relative difference of the squared distances against SciPy's, and equality."""
    if not (os.path.exists(path) and os.path.exists(ref_path)):
        return "-"
    a = np.load(path, mmap_mode="r")
    b = np.load(ref_path, mmap_mode="r")
    worst = 0.0
    equal = True
    for z in range(a.shape[0]):  # plane by plane, to keep this process small
        x, y = np.asarray(a[z], np.float64), np.asarray(b[z], np.float64)
        equal &= bool(np.array_equal(a[z], b[z]))
        rel = np.abs(x - y) / np.maximum(np.abs(y), 1e-300)
        worst = max(worst, float(rel[y > 0].max(initial=0.0)))
        if np.any((y == 0) != (x == 0)):
            return "zeros differ"
    return "bitwise equal" if equal else f"max rel {worst:.1e}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, nargs="+", default=[256, 512])
    p.add_argument("--device", default="cpu", help="device of the Warp case (cpu, cuda, ...)")
    p.add_argument("--only", nargs="+", choices=list(CASES), help="run only these cases")
    p.add_argument("--timeout", type=int, default=1800)
    p.add_argument("--json", help="write all results here")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--save", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        worker(args.worker, args.size[0], args.device, args.save)
        return
    from importlib.metadata import version

    import scipy
    import warp as wp

    print(
        f"python {platform.python_version()}, warp {wp.__version__}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}, edt {version('edt')}; "
        f"{platform.processor() or platform.machine()}, {cores()} cores; Warp on {args.device}"
    )
    names = args.only or list(CASES)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.size:
            saved = {name: os.path.join(tmp, f"{name}_{n}.npy") for name in names}
            rows = [run_case(name, n, args.device, saved[name], args.timeout) for name in names]
            ref = os.path.join(tmp, f"scipy_{n}.npy")
            for row in rows:
                row["size"] = n
                if row["case"] not in ("inputs", "scipy") and "error" not in row:
                    row["vs_scipy"] = compare(saved[row["case"]], ref)
            for f in saved.values():
                if os.path.exists(f):
                    os.remove(f)
            results.extend(rows)
    base = {r["size"]: r.get("peak_rss_gb") for r in results if r["case"] == "inputs"}
    print("\n| size | case | seconds | host s | peak RSS GB | over inputs GB | vs SciPy |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        if "error" in r:
            print(f"| {r['size']}^3 | {r['case']} | {r['error']} | | | | |")
            continue
        over = (
            f"{r['peak_rss_gb'] - base[r['size']]:.3f}" if base.get(r["size"]) is not None else "-"
        )
        host = f"{r['host_seconds']:.3f}" if "host_seconds" in r else ""
        print(
            f"| {r['size']}^3 | {r['case']} | {r['seconds']:.3f} | {host} | "
            f"{r['peak_rss_gb']:.3f} | {over} | {r.get('vs_scipy', '')} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
