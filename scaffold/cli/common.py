"""What the commands share: output paths checked before any work, the stage progress
bar and the one-paragraph summary of a generated mesh.
"""

from __future__ import annotations

import sys
from pathlib import Path


def check_output_paths(*paths) -> None:
    """Refuse before any work if an output folder is missing."""
    for path in paths:
        if path is None:
            continue
        folder = Path(path).resolve().parent
        if not folder.is_dir():
            raise ValueError(f"cannot write {path}: folder {folder} does not exist")


def stage_progress(total: int, *, quiet: bool):
    """A tqdm bar over named stages (on stderr, only on a terminal) and a closer."""
    from tqdm import tqdm

    bar = tqdm(
        total=total,
        desc="scaffold",
        unit="stage",
        file=sys.stderr,
        disable=quiet or not sys.stderr.isatty(),
        leave=False,
    )

    started = []

    def step(name: str) -> None:
        if started:
            bar.update(1)
        started.append(name)
        bar.set_description(name)

    return step, bar.close


def summary(report: dict, output: Path, report_path: str | None) -> str:
    """A short human summary of a generate report."""
    t = sum(report["timings_s"].values())
    size = " x ".join(f"{s:g}" for s in report["domain"]["size_mm"])
    cell = report["cell_size_mm"]
    cell = f"{cell[0]:g} mm" if isinstance(cell, list) else cell
    isl = report["islands"]
    lines = [
        f"{report['surface']} {report['kind']}, cell {cell}, "
        f"{report['domain']['shape']} {size} mm, voxel {report['voxel_mm']:g} mm on "
        f"{report['device']}",
        f"porosity  target {report['porosity_target']:.3f}   voxel {report['porosity_voxel']:.3f}"
        f"   mesh {report['porosity_mesh']:.3f}   worst region off by "
        f"{report['porosity_region_max_error'] or 0:.3f} "
        f"({len(report['porosity_regions'])} regions)",
        f"mesh      {report['triangles']:,} triangles, {report['bodies']} body, "
        f"watertight: {'yes' if report['watertight'] else 'NO'}, "
        f"{isl['count']} loose pieces and {isl['cavities']} closed pores "
        f"{'removed' if isl['removed'] else 'kept'}",
        f"wrote     {output}" + (f" and {report_path}" if report_path else "") + f" in {t:.1f} s",
    ]
    return "\n".join(lines)
