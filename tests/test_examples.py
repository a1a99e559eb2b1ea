"""The notebook-style examples of docs/examples run as written, with ``--device``, and use only
the names of ``import scaffold``."""

import ast
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import scaffold

EXAMPLES = Path(__file__).resolve().parent.parent / "docs" / "examples"
SMALL = ["--size", "5", "--voxel", "0.25", "--fe-voxel", "0.35", "--layers", "2"]
"""Smaller than the script's defaults: a 5 mm part, a coarse grid and stiffness model."""


def test_scan_to_print_uses_only_the_front_door():
    tree = ast.parse((EXAMPLES / "scan_to_print.py").read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert imported == {"argparse", "pathlib", "scaffold"}
    used = {
        n.attr
        for n in ast.walk(tree)
        if isinstance(n, ast.Attribute)
        and isinstance(n.value, ast.Name)
        and n.value.id == "scaffold"
    }
    assert used - {"__file__"} <= set(scaffold.__all__), used
    assert {"load_volume", "analyze", "generate", "toolpath", "mechanics", "report"} <= used


def test_scan_to_print_runs(device, tmp_path):
    out = tmp_path / "out"
    root = str(Path(scaffold.__file__).resolve().parent.parent)  # this checkout's package
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / "scan_to_print.py"), "--device", device, "-o", str(out)]
        + SMALL,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "- verified" in proc.stdout  # the G-code re-simulated clean
    for name in ("scaffold.stl", "scaffold.glb", "print.gcode", "report.html"):
        assert (out / name).stat().st_size > 0, name
    html = (out / "report.html").read_text()
    kinds = [
        json.loads(spec)["kind"]
        for spec in re.findall(
            r'<script type="application/json" id="view3d-spec-\d">(.*?)</script>', html
        )
    ]
    assert kinds == ["mesh", "lines"]
    for title in ("Analysis", "Scaffold", "PrintProgram", "Stiffness", "Young&#x27;s modulus"):
        assert title in html, title
    import trimesh

    assert trimesh.load(out / "scaffold.stl").is_watertight
