"""Benchmark: direct toolpaths (issue 5) on the real CT slice and the shrew micro-CT stack.

Measured in one process, each against a baseline:

* strand clipping: :func:`scaffold.printer.toolpath.clip_strands` (one vectorised shapely call
  for all strands) vs a loop intersecting one strand at a time (same strands, same region);
* joining: the boundary-linked zigzag vs one path per strand (``link_factor=0``), as valve
  changes, travel length and the estimated print time of the emitted G-code;
* the whole plan (outlines, profiles, Bezier fits, Algorithm 2, clipping, joining) and
  ``verify_gcode`` (lines/s).

* the issue-19 stack case: ``scaffold toolpath`` on a 100-slice 512^2 stack (the shrew scan
  mirror-tiled), ``--nozzle 0.25 --scale 20 --layers N``, wall time in a fresh process, this
  tree against a baseline tree (``--baseline PATH``, e.g. a checkout of the previous commit),
  ``--repeat`` times each, alternating; with the same layer count the two trees' G-code is
  compared byte for byte and their reports key by key (run times and paths aside).

Run: ``python bench/bench_toolpath.py`` (prints a Markdown table for bench/RESULTS.md);
``python bench/bench_toolpath.py --stack 100 [--baseline /path/to/old/tree --baseline-layers 100
--repeat 3]`` for the stack case only; ``--stack 100 --components`` times outline tracing and
Algorithm 1 on the stack's layers against the code they replace (in one process).
"""

from __future__ import annotations

import math
import platform
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def best_of(fn, repeat=3):
    best = np.inf
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def clip_loop(region, *, walk_deg, offsets):
    """Baseline: one shapely intersection per strand."""
    import math

    from shapely.geometry import LineString

    a = math.radians(walk_deg)
    n = np.array([math.cos(a), math.sin(a)])
    d = np.array([-math.sin(a), math.cos(a)])
    xmin, ymin, xmax, ymax = region.bounds
    r = max(xmax - xmin, ymax - ymin) * 2
    c = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
    out = []
    for k, v in enumerate(offsets):
        base = c + (v - c @ n) * n
        g = region.intersection(LineString([base - r * d, base + r * d]))
        for piece in getattr(g, "geoms", [g]):
            if piece.geom_type == "LineString" and not piece.is_empty:
                out.append((k, piece))
    return out


def cases():
    import pydicom.data

    from scaffold.imaging.segment import segment
    from scaffold.io.images import load_volume
    from scaffold.printer.contours import OutlineOptions, slice_outline

    ct = load_volume(pydicom.data.get_testdata_file("CT_small.dcm"))
    seg = segment(ct, threshold=200.0)
    px = ct.voxel_size_mm[1]
    opts = OutlineOptions(
        close_mm=2.0, min_hole_mm2=6.25, min_area_mm2=1.0, smooth_mm=px, simplify_mm=0.0625
    )
    yield (
        "CT_small (vertebra, 0.661 mm px)",
        slice_outline(seg.mask[0], pixel_mm=(px, px), options=opts),
    )
    shrew = load_volume(ROOT / "scaffold" / "data" / "shrew" / "shrew_trabecular_4.1um.tif")
    s = segment(shrew)
    p = shrew.voxel_size_mm[1] * 40
    opts = OutlineOptions(
        close_mm=6.0, min_hole_mm2=100.0, min_area_mm2=1.0, smooth_mm=p, simplify_mm=0.0625
    )
    yield "shrew slice 57, x40", slice_outline(s.mask[57], pixel_mm=(p, p), options=opts)


def main() -> None:
    import shapely
    import warp

    from scaffold import __version__
    from scaffold.printer.gcode import to_gcode
    from scaffold.printer.profiles import load_profile
    from scaffold.printer.spacing import spacing_from_porosity
    from scaffold.printer.toolpath import (
        Layer,
        Toolpath,
        clip_strands,
        join_strands,
        plan_toolpath,
    )
    from scaffold.printer.verify import verify_gcode

    d = 0.25
    prof = load_profile("marlin-pneumatic")
    print(
        f"CPU, 2 cores, this dev machine; {time.strftime('%Y-%m-%d')}; Python "
        f"{platform.python_version()}, shapely {shapely.__version__}, numpy {np.__version__}, "
        f"warp {warp.config.version}, warp-scaffold {__version__}"
    )
    print()
    print("| case | strands | clip loop [ms] | clip vectorised [ms] | speed-up |")
    print("|---|---|---|---|---|")
    rows2 = []
    for name, outline in cases():
        # centre on a 200 mm bed
        x0, y0, x1, y1 = outline.bounds
        outline = shapely.affinity.translate(outline, 100 - (x0 + x1) / 2, 100 - (y0 + y1) / 2)
        region = outline.buffer(-d / 2)
        x0, y0, x1, y1 = region.bounds
        spacing = spacing_from_porosity(0.6, diameter=d)
        offsets = np.arange(x0 + spacing / 2, x1, spacing)
        t_loop, _ = best_of(lambda: clip_loop(region, walk_deg=0.0, offsets=offsets))  # noqa: B023
        t_vec, strands = best_of(
            lambda: clip_strands(region, walk_deg=0.0, offsets=offsets, min_length=d)  # noqa: B023
        )
        print(
            f"| {name} | {len(offsets)} | {t_loop * 1e3:.1f} | {t_vec * 1e3:.1f} | "
            f"{t_loop / t_vec:.1f}x |"
        )
        spc = np.full(len(offsets), spacing)

        def program(
            link_factor, strands=strands, region=region, spc=spc, outline=outline, offsets=offsets
        ):
            paths = join_strands(region, strands, spc, link_factor=link_factor, clearance=d)
            layer = Layer(
                index=0,
                z_mm=d,
                walk_deg=0.0,
                offsets_mm=offsets,
                spacings_mm=spc,
                outline=outline,
                paths=tuple(paths),
            )
            tp = Toolpath(layers=(layer,), diameter_mm=d, layer_height_mm=d, theta_deg=90.0)
            return tp, to_gcode(tp, prof)

        for label, lf in (("one path per strand", 0.0), ("boundary-linked zigzag", 3.0)):
            t_join, (tp, text) = best_of(lambda lf=lf: program(lf))
            rep = verify_gcode(text, prof)
            assert rep["ok"], rep["errors"][:3]
            rows2.append(
                (
                    name,
                    label,
                    tp.path_count,
                    rep["valve_changes"],
                    rep["estimated_time_s"],
                    tp.deposited_length_mm,
                    t_join,
                )
            )
    print()
    print(
        "| case | paths | deposition paths | valve changes | est. print time [s] | "
        "deposited [mm] | join + emit [ms] |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, label, paths, valves, t_print, dep, t_join in rows2:
        print(
            f"| {name} | {label} | {paths} | {valves} | {t_print:.0f} | {dep:.0f} | "
            f"{t_join * 1e3:.0f} |"
        )

    # the whole plan, four layers of the CT slice, and verify throughput
    name, outline = next(iter(cases()))
    x0, y0, x1, y1 = outline.bounds
    outline = shapely.affinity.translate(outline, 100 - (x0 + x1) / 2, 100 - (y0 + y1) / 2)

    def grad(v):
        return 0.4 + 0.4 * (np.asarray(v) - 70) / 60

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t_plan, tp = best_of(lambda: plan_toolpath([outline] * 4, [(grad, grad)] * 4, diameter=d))
    text = to_gcode(tp, prof)
    t_ver, rep = best_of(lambda: verify_gcode(text, prof))
    n_lines = text.count("\n")
    print()
    print(
        f"plan_toolpath, 4 layers of {name}: {t_plan * 1e3:.0f} ms "
        f"({tp.path_count} paths, {sum(len(la.offsets_mm) for la in tp.layers)} strands); "
        f"verify_gcode: {n_lines} lines in {t_ver * 1e3:.0f} ms "
        f"({n_lines / t_ver:,.0f} lines/s), ok={rep['ok']}"
    )


def tiled_shrew_stack(path: Path) -> Path:
    """The shrew scan mirror-tiled to 100 x 512 x 512 voxels (4.1 um), saved as ``.npy``."""
    from scaffold.io.images import load_volume

    v = load_volume(ROOT / "scaffold" / "data" / "shrew" / "shrew_trabecular_4.1um.tif").data[:100]
    for axis in (1, 2):
        flip = np.flip(v, axis=axis)
        reps = [v, flip] * (512 // (2 * v.shape[axis]) + 1)
        v = np.concatenate(reps, axis=axis)
        v = v[:, :512] if axis == 1 else v[:, :, :512]
    np.save(path, np.ascontiguousarray(v))
    return path


def stack_case(layers: int, tree: Path, stack: Path, out: Path) -> tuple[float, float, dict]:
    """Wall and CPU time of ``scaffold toolpath`` on the stack in a fresh process, ``tree`` first.

    The CPU time (user + system of the child) is the steadier number on a shared machine: other
    jobs stretch the wall time but not the work done. Writes ``out/o-LAYERS.gcode`` and
    ``out/report-LAYERS.json``.
    """
    import json
    import os
    import resource
    import subprocess
    import sys

    out.mkdir(parents=True, exist_ok=True)
    report = out / f"report-{layers}.json"
    rss = out / "maxrss.txt"
    code = (
        "import atexit, resource, sys, warnings; warnings.simplefilter('ignore'); "
        f"atexit.register(lambda: open({str(rss)!r}, 'w').write("
        "str(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))); "
        "from scaffold.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    argv = [sys.executable, "-c", code, "toolpath", str(stack), "--voxel-size", "0.0041",
            "--nozzle", "0.25", "--scale", "20", "--layers", str(layers),
            "-o", str(out / f"o-{layers}.gcode"), "--report", str(report), "-q"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(tree)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(argv, check=True, env=env, cwd=tree)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    r = json.loads(report.read_text())
    r["_maxrss_mb"] = int(rss.read_text()) / 1024.0  # Linux: kilobytes
    return wall, cpu, r


def gcode_difference(a: str, b: str) -> tuple[int, int, float]:
    """Lines of two G-code texts that differ (same line count assumed), how many of those
    differ only in their numbers, and the largest difference of such a number (mm, s, ...)."""
    import re

    num = re.compile(r"-?\d+\.?\d*")
    la, lb = a.splitlines(), b.splitlines()
    if len(la) != len(lb):
        return max(len(la), len(lb)), 0, math.inf
    lines, numeric, worst = 0, 0, 0.0
    for x, y in zip(la, lb, strict=True):
        if x == y:
            continue
        lines += 1
        if num.sub("#", x) == num.sub("#", y):
            va, vb = (np.array([float(v) for v in num.findall(t)]) for t in (x, y))
            numeric += 1
            worst = max(worst, float(np.abs(va - vb).max()))
    return lines, numeric, worst


def same_outputs(a: Path, b: Path, layers: int) -> tuple[bool, list[str], tuple]:
    """Whether two runs wrote the same G-code bytes, the report keys that differ and
    :func:`gcode_difference` of the two programs."""
    import json

    ga, gb = ((d / f"o-{layers}.gcode").read_text() for d in (a, b))
    ra, rb = (json.loads((d / f"report-{layers}.json").read_text()) for d in (a, b))
    skip = {"time_s", "output", "plan", "previews"}
    keys = sorted(k for k in ra.keys() | rb.keys() if k not in skip and ra.get(k) != rb.get(k))
    return ga == gb, keys, gcode_difference(ga, gb)


def main_components(layers: int, repeat: int) -> None:
    """Outline tracing and Algorithm 1 on the stack's layers, each against what ran before.

    The layers as ``scaffold toolpath --nozzle 0.25 --scale 20`` makes them (Otsu, the part
    closed and filled at the print scale). Tracing: :func:`~scaffold.printer.contours.
    trace_contours` vs ``skimage.measure.find_contours`` on each smoothed padded mask;
    Algorithm 1: the design's lockstep fits vs ``fit_bezier`` per profile. Both outputs are
    checked equal. Wall and CPU (process) time, best of ``repeat``.
    """
    import tempfile

    from scipy import ndimage
    from skimage.measure import find_contours

    from scaffold.imaging.profiles import fit_bezier, quantize
    from scaffold.imaging.segment import segment
    from scaffold.printer.contours import OutlineOptions, clean_mask, trace_contours
    from scaffold.printer.toolpath import _fit_profiles, _profiles

    with tempfile.TemporaryDirectory() as tmp:
        v = np.load(tiled_shrew_stack(Path(tmp) / "shrew512.npy"))
    idx = np.minimum(len(v) - 1, ((np.arange(layers) + 0.5) * len(v) / layers).astype(int))
    grey = v[idx]
    bone = segment(grey).mask
    d, px = 0.25, 0.0041 * 20
    opts = OutlineOptions(close_mm=8 * d, min_hole_mm2=(10 * d) ** 2, min_area_mm2=(4 * d) ** 2)
    parts = np.stack([clean_mask(m, pixel_mm=(px, px), options=opts) for m in bone])
    smooth = [ndimage.gaussian_filter(np.pad(m.astype(np.float64), 1), 1.0) for m in parts]
    values = quantize(grey, 8, mask=parts).astype(np.float64)
    profiles = [p for val, m in zip(values, parts, strict=True) for p in _profiles(val, m, "part")]

    def timed(fn):
        best_wall, best_cpu, out = np.inf, np.inf, None
        for _ in range(repeat):
            t, c = time.perf_counter(), time.process_time()
            out = fn()
            best_wall = min(best_wall, time.perf_counter() - t)
            best_cpu = min(best_cpu, time.process_time() - c)
        return best_wall, best_cpu, out

    rows = []
    w0, c0, ref = timed(lambda: [find_contours(f, 0.5) for f in smooth])
    w1, c1, got = timed(lambda: [trace_contours(f, 0.5) for f in smooth])
    same = all(
        len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        for a, b in zip(ref, got, strict=True)
    )
    rings = sum(len(r) for r in got)
    rows.append((f"tracing, {layers} masks ({rings} rings)", w0, c0, w1, c1, same))
    fit = {"initial_points": 4, "mse_threshold": 0.05}
    w0, c0, ref = timed(lambda: [fit_bezier(p, **fit) for p in profiles])
    w1, c1, got = timed(lambda: _fit_profiles(profiles, **fit))
    same = all(
        [(s.start, s.stop, s.mse) for s in a.segments]
        == [(s.start, s.stop, s.mse) for s in b.segments]
        for a, b in zip(ref, got, strict=True)
    )
    segs = sum(len(f.segments) for f in got)
    rows.append((f"Algorithm 1, {len(profiles)} profiles ({segs} segments)", w0, c0, w1, c1, same))
    print(f"load average before: {__import__('os').getloadavg()[0]:.1f}")
    print()
    print("| stage | before: wall / CPU [s] | now: wall / CPU [s] | speed-up (CPU) | same output |")
    print("|---|---|---|---|---|")
    for name, w0, c0, w1, c1, same in rows:
        print(
            f"| {name} | {w0:.2f} / {c0:.2f} | {w1:.2f} / {c1:.2f} | {c0 / c1:.1f}x | "
            f"{'yes' if same else 'NO'} |"
        )


def main_stack(layers: int, baseline: Path | None, baseline_layers: int, repeat: int) -> None:
    import os
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        stack = tiled_shrew_stack(tmp / "shrew512.npy")
        print(f"load average before: {os.getloadavg()[0]:.1f}")
        print()
        print("| tree | layers | run | wall [s] (fresh process, imports included) | CPU [s] | "
              "peak RSS [MB] | error proposed [%] | fit / paper / uniform [%] |")  # fmt: skip
        print("|---|---|---|---|---|---|---|---|")
        runs = [("this tree", ROOT, layers)]
        if baseline is not None:
            runs.append(("baseline", baseline, baseline_layers))
        for rep in range(max(1, repeat)):  # alternating, so both see the same machine load
            for label, tree, n in runs:
                wall, cpu, r = stack_case(n, tree, stack, tmp / label.replace(" ", "-"))
                errs = " / ".join(
                    f"{r[k]:.1f}" if k in r else "-"
                    for k in (
                        "porosity_error_fit",
                        "porosity_error_paper",
                        "porosity_error_uniform",
                    )
                )
                print(
                    f"| {label} | {n} | {rep + 1} | {wall:.1f} | {cpu:.1f} | "
                    f"{r['_maxrss_mb']:.0f} | {r['porosity_error_proposed']:.1f} | {errs} |",
                    flush=True,
                )
        if baseline is not None and baseline_layers == layers:
            same, keys, (lines, numeric, worst) = same_outputs(
                tmp / "this-tree", tmp / "baseline", layers
            )
            print()
            print(
                f"G-code byte-equal to the baseline's: {'yes' if same else 'NO'}"
                + (
                    ""
                    if same
                    else f" ({lines} lines differ, {numeric} of them only in their numbers, "
                    f"by at most {worst:g})"
                )
                + f"; report keys that differ (run time and paths aside): "
                f"{', '.join(keys) or 'none'}"
            )


if __name__ == "__main__":
    import argparse
    import sys

    sys.path.insert(0, str(ROOT))  # this tree's scaffold, whatever is installed

    ap = argparse.ArgumentParser()
    ap.add_argument("--stack", type=int, metavar="LAYERS", help="only the 512^2 stack case")
    ap.add_argument("--baseline", type=Path, help="tree of the baseline (stack case)")
    ap.add_argument("--baseline-layers", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=1, help="runs of each tree (stack case)")
    ap.add_argument(
        "--components", action="store_true", help="with --stack: tracing and Algorithm 1 only"
    )
    a = ap.parse_args()
    if a.stack and a.components:
        main_components(a.stack, max(1, a.repeat))
    elif a.stack:
        main_stack(a.stack, a.baseline, a.baseline_layers, a.repeat)
    else:
        main()
