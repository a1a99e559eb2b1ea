"""G-code: valve discipline read back line by line, bed limits, golden files per profile, and
`scaffold verify`'s verdicts on clean programs and on planted faults.

Golden files: ``tests/golden/toolpath_<profile>.gcode``. After an intended change to the output,
regenerate them with ``UPDATE_GOLDEN=1 python3 -m pytest -q tests/test_toolpath_gcode.py`` and
review the diff in git.
"""

import copy
import difflib
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, box

from scaffold.io.toolpath import toolpath_document
from scaffold.printer.gcode import HEADER_END, read_header, to_gcode
from scaffold.printer.profiles import builtin_profiles, load_profile
from scaffold.printer.toolpath import DepositionPath, Layer, Toolpath, plan_toolpath
from scaffold.printer.verify import verify_gcode

GOLDEN = Path(__file__).with_name("golden")
PROFILES = builtin_profiles()


def small_design():
    outline = box(20, 20, 30, 26).difference(Point(25, 23).buffer(1.5, quad_segs=4))
    px = lambda x: 0.55 + 0.03 * (np.asarray(x) - 20)  # noqa: E731
    py = lambda y: np.full(np.shape(y), 0.7)  # noqa: E731
    return plan_toolpath([outline, outline], [(px, py)] * 2, diameter=0.4)


@pytest.fixture(scope="module")
def design():
    return small_design()


@pytest.fixture(scope="module")
def plan(design):
    return json.loads(json.dumps(toolpath_document(design)))


def commands(text):
    return [ln.split(";", 1)[0].strip() for ln in text.splitlines() if ln.split(";", 1)[0].strip()]


@pytest.mark.parametrize("name", PROFILES)
def test_valve_discipline(design, name):
    prof = load_profile(name)
    text = to_gcode(design, prof)
    opens = {prof.fill(c, tool=t) for c in prof.valve_open if c != "M400" for t in (0, 1)}
    closes = {prof.fill(c, tool=t) for c in prof.valve_close if c != "M400" for t in (0, 1)}
    is_open, prev, g1_open, tool = False, "", 0, "T0"
    xyz = {}
    for cmd in commands(text):
        if cmd in opens or cmd in closes:
            assert prev == "M400", f"{cmd} without an M400 fence"
            is_open = cmd in opens
        elif cmd.startswith("G0 "):
            assert not is_open, f"travel {cmd} with the valve open"
        elif cmd.startswith("G1 "):
            g1_open += is_open
            if is_open and tool == "T0":
                assert "Z" not in cmd, "deposition must stay in the layer plane"
        elif is_open:
            assert cmd.startswith("G4") or cmd == "M400", f"{cmd} while the valve is open"
        if re.fullmatch(r"T\d", cmd):
            tool = cmd
        if cmd == "G91":
            xyz = None
        for axis, v in re.findall(r"([XYZ])(-?\d+\.\d+)", cmd):
            if xyz is not None:
                xyz[axis] = float(v)
                lo, hi = {"X": prof.bed_x, "Y": prof.bed_y, "Z": prof.bed_z}[axis]
                assert lo <= float(v) <= hi
        prev = cmd
    assert not is_open
    assert g1_open > 20
    if prof.pressure_off:
        body = commands(text)
        offs = [i for i, c in enumerate(body) if c == prof.fill(prof.pressure_off, tool=0)]
        sets = [
            i
            for i, c in enumerate(body)
            if c == prof.fill(prof.pressure_set, tool=0, kpa=prof.bioink.pressure_kpa)
        ]
        assert offs and max(offs) > max(sets)  # bio-ink pressure off after its last set


@pytest.mark.parametrize("name", PROFILES)
def test_header_metadata(design, name):
    text = to_gcode(design, load_profile(name), metadata={"porosity_mean": "0.700"})
    head = read_header(text)
    for key in (
        "generator",
        "profile",
        "nozzle_mm",
        "theta_deg",
        "layers",
        "material_volume_mm3",
        "estimated_time_s",
        "bounds_mm",
        "valve_open",
        "valve_close",
        "porosity_mean",
    ):
        assert key in head
    assert head["layers"] == "2" and head["profile"] == name
    assert float(head["material_volume_mm3"]) == pytest.approx(design.material_volume_mm3, 1e-3)
    # bounds in the header equal the extremes of the coordinates in the program (absolute part)
    body = text.split(HEADER_END, 1)[1].split("; end: valve closed")[0]
    xs = [float(v) for v in re.findall(r"X(-?\d+\.\d+)", body)]
    b = head["bounds_mm"].split()
    assert float(b[1]) == pytest.approx(min(xs)) and float(b[2]) == pytest.approx(max(xs))
    # estimated time agrees with the verifier's independent re-simulation within 1 % (the end
    # code, after the header's estimate, left out)
    report = verify_gcode(text.split("; end: valve closed")[0], load_profile(name))
    assert float(head["estimated_time_s"]) == pytest.approx(report["estimated_time_s"], rel=0.01)


@pytest.mark.parametrize("name", PROFILES)
def test_golden_gcode(design, name):
    text = to_gcode(design, load_profile(name), generator="warp-scaffold (golden test)")
    path = GOLDEN / f"toolpath_{name}.gcode"
    if os.environ.get("UPDATE_GOLDEN"):
        path.write_text(text, encoding="utf-8")
    assert path.is_file(), f"{path} missing: run with UPDATE_GOLDEN=1 to create it"
    expected = path.read_text(encoding="utf-8")
    if text != expected:
        diff = "".join(
            difflib.unified_diff(
                expected.splitlines(keepends=True),
                text.splitlines(keepends=True),
                fromfile=str(path),
                tofile="generated",
                n=2,
            )
        )
        pytest.fail(f"G-code differs from the golden file (UPDATE_GOLDEN=1 to accept):\n{diff}")


def test_part_outside_the_bed_is_refused():
    far = plan_toolpath(
        [box(190, 10, 205, 20)], [(lambda x: np.full(np.shape(x), 0.7),) * 2], diameter=0.4
    )
    with pytest.raises(ValueError, match="outside the bed of marlin-pneumatic"):
        to_gcode(far, load_profile("marlin-pneumatic"))


@pytest.mark.parametrize("name", PROFILES)
def test_verify_passes_on_emitted_program(design, plan, name):
    prof = load_profile(name)
    report = verify_gcode(to_gcode(design, prof), prof, plan=plan)
    assert report["ok"], report["errors"]
    assert report["strands_outside"] == 0
    assert report["min_strand_gap_mm"] >= 0.4
    assert report["regions"] and all(
        abs(r["achieved_porosity"] - r["target_porosity"]) < 0.05 for r in report["regions"]
    )
    assert report["ends_valve_closed"] and report["ends_pressure_off"]


def _kinds(report):
    return {e["kind"] for e in report["errors"]}


def test_verify_catches_valve_open_during_travel(design, plan):
    prof = load_profile("marlin-pneumatic")
    lines = to_gcode(design, prof).splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("G0 X"))
    lines[i:i] = ["M400", "M42 P16 S255"]
    report = verify_gcode("\n".join(lines) + "\n", prof, plan=plan)
    assert not report["ok"]
    assert any("valve open during a G0 travel" in e["message"] for e in report["errors"])


def test_verify_catches_missing_fence_and_valve_left_open(design, plan):
    prof = load_profile("klipper-pneumatic")
    text = to_gcode(design, prof)
    lines = text.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln == "SET_PIN PIN=valve0 VALUE=1")
    assert lines[i - 1] == "M400"
    del lines[i - 1]
    last_open = max(k for k, ln in enumerate(lines) if ln == "SET_PIN PIN=valve0 VALUE=1")
    lines = lines[:last_open] + [
        ln for ln in lines[last_open:] if ln != "SET_PIN PIN=valve0 VALUE=0"
    ]
    report = verify_gcode("\n".join(lines) + "\n", prof, plan=plan)
    assert {"fence", "valve"} <= _kinds(report)
    assert not report["ends_valve_closed"]


def test_verify_catches_pressure_left_on(design):
    prof = load_profile("cellink-biox")
    text = to_gcode(design, prof).replace("M773 T0 P0\n", "")
    report = verify_gcode(text, prof)
    assert "pressure" in _kinds(report) and not report["ends_pressure_off"]


def test_verify_catches_strand_outside_contour(design, plan):
    prof = load_profile("marlin-pneumatic")
    lines = to_gcode(design, prof).splitlines()
    # first deposition move of the program: push it 3 mm beyond the outline's right edge
    i = next(k for k, ln in enumerate(lines) if ln.startswith("G1 X") or ln.startswith("G1 Y"))
    lines[i] = "G1 X29.000 Y22.000"
    report = verify_gcode("\n".join(lines) + "\n", prof, plan=plan)
    assert "contour" in _kinds(report)
    assert report["strands_outside"] >= 1


def test_verify_catches_out_of_bed(design, plan):
    prof = load_profile("reprap-pneumatic")
    text = to_gcode(design, prof)
    lines = text.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("G0 X"))
    lines[i] = "G0 X250.000 Y22.000"
    report = verify_gcode("\n".join(lines) + "\n", prof, plan=plan)
    assert any(
        e["kind"] == "bounds" and "X250.000 is outside the bed" in e["message"]
        for e in report["errors"]
    )


def test_verify_catches_overlapping_strands():
    d = 0.4
    outline = box(10, 10, 20, 20)
    # two parallel 8 mm strands 0.2 mm apart (half a diameter: overlapping)
    paths = (
        DepositionPath(points=np.array([[12.0, 11.0], [12.0, 19.0]]), spacing_mm=np.array([0.2])),
        DepositionPath(points=np.array([[12.2, 19.0], [12.2, 11.0]]), spacing_mm=np.array([0.2])),
    )
    layer = Layer(
        index=0,
        z_mm=0.4,
        walk_deg=0.0,
        offsets_mm=np.array([12.0, 12.2]),
        spacings_mm=np.array([0.2, 0.2]),
        outline=outline,
        paths=paths,
    )
    tp = Toolpath(layers=(layer,), diameter_mm=d, layer_height_mm=d, theta_deg=90.0)
    prof = load_profile("marlin-pneumatic")
    report = verify_gcode(to_gcode(tp, prof), prof, plan=toolpath_document(tp))
    assert "overlap" in _kinds(report)
    assert report["min_strand_gap_mm"] == pytest.approx(0.2, abs=1e-3)


def test_verify_catches_porosity_off_target(design, plan):
    prof = load_profile("marlin-pneumatic")
    bad = copy.deepcopy(plan)
    bad["regions"][0]["target_porosity"] += 0.2
    report = verify_gcode(to_gcode(design, prof), prof, plan=bad)
    assert _kinds(report) == {"porosity"}


def test_verify_refuses_unsupported_commands(design):
    prof = load_profile("marlin-pneumatic")
    text = to_gcode(design, prof).replace("G28\n", "G28\nG2 X1 Y1 I1 J0\n")
    report = verify_gcode(text, prof)
    assert "unsupported" in _kinds(report)


def test_verify_catches_strand_across_a_hole(design, plan):
    # the design's outline has a 1.5 mm hole at (25, 23): a strand straight through it is
    # inside the outer contour but deposits into the hole
    prof = load_profile("marlin-pneumatic")
    lines = to_gcode(design, prof).splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("G1 X") or ln.startswith("G1 Y"))
    lines[i + 1 : i + 1] = ["G1 X25.000 Y21.000", "G1 X25.000 Y25.000"]
    report = verify_gcode("\n".join(lines) + "\n", prof, plan=plan)
    assert "contour" in _kinds(report)


@pytest.mark.parametrize("name", PROFILES)
def test_crosslinker_per_layer_or_at_the_end(design, name):
    prof = load_profile(name)
    cmds = commands(to_gcode(design, prof))
    selects = sum(c == prof.crosslinker.select for c in cmds)
    dwell = prof.fill(prof.dwell, ms=prof.crosslinker.dwell_s * 1000)
    expected = {"per-layer": len(design.layers), "end": 1, "none": 0}[prof.crosslinker.mode]
    assert selects == expected
    assert sum(c == dwell for c in cmds) >= expected
    # after the last cross-linker select, no bio-ink deposition happens at the end mode
    if prof.crosslinker.mode == "end":
        last = max(i for i, c in enumerate(cmds) if c == prof.crosslinker.select)
        assert prof.bioink.select not in cmds[last:]


def test_user_profile_with_a_macro_in_its_start_code(design, plan, tmp_path):
    src = load_profile("klipper-pneumatic").source
    text = (
        Path(src)
        .read_text()
        .replace('start = ["G21", "G90", "G28"]', 'start = ["G21", "G90", "G28", "PURGE_LINE"]')
    )
    assert "PURGE_LINE" in text
    user = tmp_path / "my-klipper.toml"
    user.write_text(text)
    prof = load_profile(user)
    program = to_gcode(design, prof)
    assert "PURGE_LINE" in commands(program)
    report = verify_gcode(program, prof, plan=plan)
    assert report["ok"], report["errors"]
    # the same line is refused when the profile does not name it
    other = verify_gcode(program, load_profile("klipper-pneumatic"), plan=plan)
    assert "unsupported" in _kinds(other)


def test_batch_reused_at_another_feed_is_the_fresh_batch():
    """The cross-linker's batch over the strands takes the deposition batch's words: the same
    lines, checks, bounds and (at its own feed) move times as one worked out from scratch."""
    from scaffold.printer.gcode import _Batch

    prof = load_profile("marlin-pneumatic")
    rng = np.random.default_rng(5)
    polylines = [100 + np.cumsum(rng.normal(0, 0.7, (n, 2)), axis=0) for n in (5, 1, 9, 3)]
    polylines.append(np.array([[100.0, 100.0], [100.0, 100.0], [101.0, 100.0]]))  # a dropped move
    first = _Batch("G1", polylines, feed=prof.print_feed, profile=prof)
    fresh = _Batch("G1", polylines, feed=777.0, profile=prof)
    reused = _Batch("G1", polylines, feed=777.0, profile=prof, like=first)
    assert reused.step == fresh.step and reused.step != first.step
    for key in ("lines", "lo", "hi", "end", "start"):
        assert getattr(reused, key) == getattr(fresh, key), key
    np.testing.assert_array_equal(reused.ok, fresh.ok)
    copies = [pl.copy() for pl in polylines]  # other arrays: worked out afresh
    assert _Batch("G1", copies, feed=777.0, profile=prof, like=first).dist is not first.dist
