"""Benchmark: ``scaffold demo`` (= ``scaffold run`` on the shrew scan) and where its time goes.

Baseline, in the same process: the previous demo, a uniform gyroid of the same 10 mm box at the
same 0.1 mm voxel (generate + STL + report), i.e. the cost of the scaffold alone. Then the new
demo end to end, with its stages from the reports (analysis measures, graded generate, toolpath,
figures and HTML = the rest). The Warp module cache is warmed first by one small run.

    python bench/bench_run.py [--repeat 2]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import platform
import tempfile
import time
import warnings
from pathlib import Path


def old_demo(folder: Path) -> float:
    from scaffold.design.specs import Domain, Grid, Lattice
    from scaffold.generation.generate import generate
    from scaffold.io.files import write_json
    from scaffold.io.mesh import export_mesh

    t0 = time.perf_counter()
    lattice = Lattice(surface="gyroid", kind="network", porosity=0.7, cell_size=2.5)
    domain = Domain.box(10.0, 10.0, 10.0)
    result = generate(lattice, domain, Grid.covering(domain, voxel=0.1))
    export_mesh(result.mesh, folder / "gyroid.stl")
    write_json(folder / "gyroid.json", result.report)
    return time.perf_counter() - t0


def new_demo(folder: Path) -> tuple[float, dict]:
    from scaffold.cli import main

    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["demo", "-o", str(folder)]) == 0
    total = time.perf_counter() - t0
    analysis = json.loads((folder / "analysis.json").read_text())["timings_s"]
    scaffold = json.loads((folder / "gyroid.json").read_text())["timings_s"]
    toolpath = json.loads((folder / "toolpath.json").read_text())["time_s"]
    stages = {
        "analysis": sum(analysis.values()),
        "local thickness (in analysis)": analysis.get("local thickness", 0.0),
        "graded generate": sum(scaffold.values()),
        "toolpath": toolpath,
    }
    stages["files, figures, verify, HTML"] = total - (
        stages["analysis"] + stages["graded generate"] + stages["toolpath"]
    )
    return total, stages


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    import numpy
    import warp

    from scaffold import __version__

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        old_demo(tmp)  # warm the kernel cache
        base = min(old_demo(tmp) for _ in range(args.repeat))
        runs = []
        for k in range(args.repeat):
            out = tmp / f"demo{k}"
            runs.append(new_demo(out))
        total, stages = min(runs, key=lambda r: r[0])
    print(
        f"warp-scaffold {__version__}, warp {warp.config.version}, numpy {numpy.__version__}, "
        f"Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}"
    )
    print(f"baseline: uniform 10 mm gyroid at 0.1 mm (old demo)  {base:6.1f} s")
    print(f"scaffold demo (in process, best of {args.repeat})            {total:6.1f} s")
    for name, t in stages.items():
        print(f"    {name:32s} {t:6.1f} s")


if __name__ == "__main__":
    main()
