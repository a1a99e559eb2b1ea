"""From the shipped micro-CT scan to a graded scaffold, its G-code, its stiffness and a report.

A notebook in script form (each ``# %%`` is a cell; Jupyter, VS Code and Spyder run them as
such), using only the names of ``import scaffold``. The same script runs on the CPU and on a
GPU, unchanged::

    python docs/examples/scan_to_print.py --device cpu -o scan-to-print
    python docs/examples/scan_to_print.py --device cuda -o scan-to-print --voxel 0.05

The defaults are small (a 6 mm part on a 0.2 mm grid, a coarse stiffness model) so that the
tests run it in seconds; ``--size 10 --voxel 0.1 --fe-voxel 0.2`` is about ``scaffold demo``'s
part.
"""

# %%
import argparse
from pathlib import Path

import scaffold

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
parser.add_argument("-o", "--output-dir", default="scan-to-print", help="folder for the files")
parser.add_argument("--size", type=float, default=6.0, help="longest edge of the part, mm")
parser.add_argument("--cell-size", type=float, default=2.5, help="unit-cell edge, mm")
parser.add_argument("--voxel", type=float, default=0.2, help="scaffold grid spacing, mm")
parser.add_argument("--fe-voxel", type=float, default=0.3, help="stiffness model voxel, mm")
parser.add_argument("--layers", type=int, default=4, help="printed layers of the G-code")
args = parser.parse_args()
out = Path(args.output_dir)
out.mkdir(exist_ok=True)

# %% [markdown]
# The scan: 0.47 mm of shrew trabecular bone at 4.1 um voxels, shipped with the package.

# %%
scan = scaffold.load_volume(
    Path(scaffold.__file__).parent / "data" / "shrew" / "shrew_trabecular_4.1um.tif"
)

# %% [markdown]
# The scan is laid onto the part `scale` times larger: lengths grow, porosity values stay the
# bone's. A TPMS cell is the smallest thing whose porosity can be set, so the porosity map's
# window is one cell at print scale (sampled every quarter window).

# %%
extent_mm = max(n * v for n, v in zip(scan.shape, scan.voxel_size_mm, strict=True))
scale = args.size / extent_mm
window = args.cell_size / scale
stride = max(1, int(window / (4 * scan.voxel_size_mm[0])))
a = scaffold.analyze(scan, window=window, map_stride=stride, thickness=False, device=args.device)
print(a)
print(f"BV/TV {a['bv_tv']:.3f}, porosity {a['porosity']:.3f}, BS/BV {a['bs_bv_per_mm']:.1f} /mm")

# %%
porosity = a.porosity_map(window, stride=stride)  # the map measured above
s = scaffold.generate(
    surface="gyroid",
    kind="network",
    porosity=porosity,
    map_scale=scale,
    cell_size=args.cell_size,
    voxel=args.voxel,
    device=args.device,
)
print(s)
s.save(out / "scaffold.stl")
s.save(out / "scaffold.glb")

# %% [markdown]
# Direct printing (Ahsan et al.): strands spaced by the scan's grey-value profiles, no STL.

# %%
p = scaffold.toolpath(scan, nozzle=0.25, layers=args.layers, scale=scale, printer="cellink-biox")
p.save(out / "print.gcode")
check = p.verify()
print(p, "- verified" if check["ok"] else f"- {len(check['errors'])} check(s) FAILED")

# %% [markdown]
# Stiffness: a voxel finite-element compression test of the scaffold's mesh (Ti6Al4V). On a
# coarse voxel a thin strut can lose its last face contact: such loose voxels carry no load and
# are dropped.

# %%
k = scaffold.mechanics(s, voxel=args.fe_voxel, drop_islands=True, device=args.device)
print(k)

# %%
scaffold.report(a, s, p, k, title="shrew scan to print").save(out / "report.html")
print(f"wrote {out}/: scaffold.stl, scaffold.glb, print.gcode, report.html")
