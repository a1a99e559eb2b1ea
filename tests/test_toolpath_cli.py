"""`scaffold toolpath` and `scaffold verify` end to end: real CT, the shrew micro-CT stack, a
porosity-map phantom with a known gradient, and every bad-input path (exit 2, no output file)."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from scaffold.cli import main

SHREW = Path(__file__).parents[1] / "scaffold" / "data" / "shrew" / "shrew_trabecular_4.1um.tif"


@pytest.fixture(scope="module")
def ct_small():
    pydicom_data = pytest.importorskip("pydicom.data")
    return pydicom_data.get_testdata_file("CT_small.dcm")


def run_quiet(argv):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # clamping warnings are expected on CT
        return main(argv)


def test_toolpath_on_real_ct_then_verify(tmp_path, ct_small, capsys):
    out, rep, plan, prev = (tmp_path / n for n in ("out.gcode", "r.json", "p.json", "prev"))
    argv = [
        "toolpath", ct_small, "--printer", "marlin-pneumatic", "--nozzle", "0.25",
        "--layers", "4", "-o", str(out), "--report", str(rep), "--plan", str(plan),
        "--preview", str(prev),
    ]  # fmt: skip
    assert run_quiet(argv) == 0
    r = json.loads(rep.read_text())
    for key in (
        "porosity_error_proposed", "porosity_error_fit", "porosity_error_paper",
        "porosity_error_uniform", "mapping_bounds_active", "spacing_mm", "valve_open",
        "valve_close", "layers", "material_volume_mm3", "estimated_time_s", "bounds_mm",
    ):  # fmt: skip
        assert key in r
    assert r["layers"] == 4 and len(r["spacing_mm"]) == 4
    assert r["valve_open"] == ["M400", "M42 P16 S255"]
    assert r["valve_close"] == ["M400", "M42 P16 S0"]
    assert all(min(s) >= 0.25 - 1e-9 for s in r["spacing_mm"])  # never overlapping
    # the vertebra is a few cm across (128 px of 0.661 mm), centred on the 200 x 200 mm bed
    (x0, x1), (y0, y1) = r["bounds_mm"]["x"], r["bounds_mm"]["y"]
    assert 20 < x1 - x0 < 85 and 20 < y1 - y0 < 85
    assert abs(0.5 * (x0 + x1) - 100) < 1 and abs(0.5 * (y0 + y1) - 100) < 1
    assert r["input"]["threshold"] == 200.0  # HU image: the bone default
    text = out.read_text()
    assert text.startswith("; generator: warp-scaffold")
    assert "; porosity_error_proposed_pct:" in text
    pngs = sorted(p.name for p in prev.iterdir())
    layers = [f"layer_{i:03d}.png" for i in range(4)]
    assert pngs == sorted([*layers, "designs_compared.png", "porosity_maps.png"])
    # the printed design is the fitted one, never worse than the other two on the same pixels
    assert r["spacing"] == "fit"
    assert r["porosity_error_proposed"] == r["porosity_error_fit"]
    assert r["porosity_error_fit"] < r["porosity_error_uniform"]
    assert r["porosity_error_fit"] <= r["porosity_error_paper"]
    import matplotlib.image

    assert matplotlib.image.imread(prev / "porosity_maps.png").shape[2] in (3, 4)
    capsys.readouterr()
    assert main(["verify", str(out), "--printer", "marlin-pneumatic", "--plan", str(plan)]) == 0
    assert "verify: OK" in capsys.readouterr().out


def test_toolpath_on_shrew_stack(tmp_path):
    out, plan, rep = tmp_path / "s.gcode", tmp_path / "s.json", tmp_path / "r.json"
    argv = [
        "toolpath", str(SHREW), "--printer", "klipper-pneumatic", "--nozzle", "0.4",
        "--scale", "40", "--layers", "2", "--close", "6", "--min-hole", "100",
        "-o", str(out), "--plan", str(plan), "--report", str(rep), "-q",
    ]  # fmt: skip
    assert run_quiet(argv) == 0
    r = json.loads(rep.read_text())
    # 114 px x 4.1 um x 40 = 18.7 mm across
    assert r["bounds_mm"]["x"][1] - r["bounds_mm"]["x"][0] == pytest.approx(18.7, abs=1.0)
    assert r["input"]["slices"] == [28, 86]  # layers sample the stack at (i + 0.5) / 2
    # the image's porosity inside the outline: the ROI's pore fraction is 1 - 0.2935
    assert 0.5 < r["porosity_image_mean"] < 0.8
    assert r["porosity_error_proposed"] < r["porosity_error_uniform"]
    assert r["porosity_error_proposed"] <= r["porosity_error_paper"]
    # the fitted grey mapping stays physical and reachable; the bound it rests on is named
    pore, bone = (float(v) for v in re.findall(r"-> (-?[\d.]+)", r["mapping"])[:2])
    assert 0.2146 <= bone <= pore <= 0.95
    assert r["mapping_bounds_active"] == ["top level (bone) at the lower bound 0.2146"]
    assert main(["verify", str(out), "--plan", str(plan), "-q"]) == 0


def test_porosity_map_gradient_is_followed(tmp_path):
    # phantom: porosity rises linearly from 0.35 (x = 0) to 0.85 (x = 30 mm), uniform in y
    ny, nx = 40, 60
    p = np.tile(np.linspace(0.35, 0.85, nx, dtype=np.float32), (ny, 1))[None]
    src = tmp_path / "map.npz"
    np.savez(src, porosity=p, voxel_size_mm=np.array([0.5, 0.5, 0.5]), origin_mm=np.zeros(3))
    out, rep = tmp_path / "m.gcode", tmp_path / "m.json"
    argv = ["toolpath", str(src), "--nozzle", "0.3", "--layers", "2", "-o", str(out),
            "--report", str(rep), "-q", "--spacing", "paper"]  # fmt: skip
    assert main(argv) == 0
    r = json.loads(rep.read_text())
    assert r["porosity_error_proposed"] == r["porosity_error_paper"]
    # spacings along X follow eq. 3 of the local porosity: widest where the part is most porous
    sx = np.array(r["spacing_mm"][0])
    assert sx[-1] > 2 * sx[0]
    assert sx[0] == pytest.approx(np.pi * 0.3 * 2 / (8 * (1 - 0.36)), rel=0.05)
    # eq. 4 averages the X layer (following the gradient) with the Y layer (the row means, a
    # uniform 0.6), so the design follows half the gradient: still well ahead of uniform
    assert r["porosity_error_proposed"] < 0.6 * r["porosity_error_uniform"]
    assert r["porosity_design"]["mean"] == pytest.approx(0.6, abs=0.05)
    # the fitted gaps follow the whole gradient: u(x) + v(y) can match a function of x alone
    assert main([*argv[:-2], "--spacing", "fit"]) == 0
    fit = json.loads(rep.read_text())
    assert fit["porosity_error_proposed"] == pytest.approx(r["porosity_error_fit"])
    assert fit["porosity_error_proposed"] < min(3.0, 0.3 * r["porosity_error_paper"])
    assert fit["porosity_design"]["mean"] == pytest.approx(0.6, abs=0.01)


def _fails_cleanly(argv, capsys, out: Path, match: str):
    assert run_quiet(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0] and "Traceback" not in err[0]
    assert not out.exists()


def test_bad_input_exit_2_without_output(tmp_path, ct_small, capsys):
    out = tmp_path / "x.gcode"
    base = ["toolpath", ct_small, "-o", str(out), "--layers", "2"]
    _fails_cleanly([*base, "--nozzle", "-1"], capsys, out, "--nozzle must be a positive")
    _fails_cleanly(
        [*base, "--nozzle", "0.25", "--printer", "nope"], capsys, out, "built in: cellink-biox"
    )
    _fails_cleanly(
        ["toolpath", str(tmp_path / "missing.tif"), "--nozzle", "0.25", "-o", str(out)],
        capsys,
        out,
        "missing.tif",
    )
    _fails_cleanly([*base, "--nozzle", "0.25", "--at", "5", "5"], capsys, out, "outside the bed")
    # a given mapping below the reachable minimum, Algorithm 2 asked to refuse it
    bad_range = ["--porosity-range", "0.05", "0.2", "--spacing", "paper", "--on-overlap", "raise"]
    _fails_cleanly([*base, "--nozzle", "0.25", *bad_range], capsys, out, "below 0.2146")
    _fails_cleanly(
        [*base, "--nozzle", "0.25", "--max-gap-change", "-0.1"], capsys, out, "--max-gap-change"
    )
    _fails_cleanly([*base, "--nozzle", "0.25", "--max-gap", "0.1"], capsys, out, "below the strand")
    _fails_cleanly(
        [*base, "--nozzle", "0.25", "--compare-cells", "-3"], capsys, out, "--compare-cells"
    )
    _fails_cleanly(
        [*base, "--nozzle", "0.25", "--compare-cells", "100000000"], capsys, out, "compared pixels"
    )


def test_verify_cli_fails_on_planted_fault(tmp_path, capsys):
    src = tmp_path / "map.npz"
    p = np.full((1, 30, 30), 0.6, dtype=np.float32)
    np.savez(src, porosity=p, voxel_size_mm=np.array([0.5, 0.5, 0.5]), origin_mm=np.zeros(3))
    out, plan = tmp_path / "m.gcode", tmp_path / "m.json"
    argv = ["toolpath", str(src), "--nozzle", "0.4", "--layers", "2", "--printer",
            "reprap-pneumatic", "-o", str(out), "--plan", str(plan), "-q"]  # fmt: skip
    assert main(argv) == 0
    lines = out.read_text().splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("G0 X"))
    lines[i:i] = ["M400", "M42 P0 S1"]
    bad = tmp_path / "bad.gcode"
    bad.write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    assert main(["verify", str(bad), "--plan", str(plan)]) == 1
    err = capsys.readouterr().err
    assert "FAIL [valve]" in err and "valve open during a G0 travel" in err
    assert main(["verify", str(tmp_path / "none.gcode")]) == 2
