"""`scaffold run`: one folder with the mesh, G-code, reports, figures, HTML and the recipe."""

import json
import tomllib

import numpy as np
import pytest
import trimesh

from scaffold.cli import main


@pytest.fixture(scope="module")
def phantom_run(tmp_path_factory):
    """One run on the two-porosity random phantom (tests/test_run_pipeline.py), 2 layers."""
    import contextlib
    import io

    from test_run_pipeline import random_phantom

    tmp = tmp_path_factory.mktemp("run")
    vol = random_phantom()
    scan = tmp / "scan.npz"
    np.savez(scan, data=vol.data, voxel_size_mm=np.asarray(vol.voxel_size_mm))
    out = tmp / "out"
    argv = ["run", str(scan), "-o", str(out), "--voxel", "0.25", "--no-thickness", "--layers", "2"]
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        status = main(argv)
    return status, stdout.getvalue(), out, scan


def test_run_writes_one_folder(phantom_run):
    status, text, out, _ = phantom_run
    assert status == 0
    for name in (
        "gyroid.stl",
        "gyroid.json",
        "analysis.json",
        "porosity_map.npz",
        "print.gcode",
        "print-plan.json",
        "toolpath.json",
        "verify.json",
        "run.json",
        "report.html",
        "recipe.toml",
        "figures/segmentation.png",
        "figures/porosity_map.png",
        "figures/profiles.png",
        "figures/scaffold_sections.png",
        "figures/porosity_agreement.png",
        "figures/toolpath/layer_000.png",
    ):
        assert (out / name).is_file(), name
        assert str(out / name).split("/")[-1] in text or name.startswith("figures/"), name
    assert "report.html" in text and "gyroid.stl" in text and "print.gcode" in text
    assert trimesh.load(out / "gyroid.stl").is_watertight


def test_run_report_ties_the_stages_together(phantom_run):
    _, _, out, scan = phantom_run
    run = json.loads((out / "run.json").read_text())
    analysis = json.loads((out / "analysis.json").read_text())
    scaffold = json.loads((out / "gyroid.json").read_text())
    verify = json.loads((out / "verify.json").read_text())
    assert run["scale"] == pytest.approx(25.0)
    assert run["analysis"]["porosity"] == analysis["porosity"]
    # the phantom's bone fraction (0.4 and 0.2 halves): porosity 0.7
    assert analysis["porosity"] == pytest.approx(0.7, abs=0.01)
    assert scaffold["porosity_target"] == pytest.approx(run["porosity_map_on_part"]["mean"], 0.01)
    assert run["scaffold"]["porosity_voxel"] == scaffold["porosity_voxel"]
    assert verify["ok"] and run["verify"]["ok"]
    assert run["toolpath"]["layers"] == 2
    assert run["toolpath"]["command"].startswith(f"scaffold toolpath {scan} --printer ")
    # the map the scaffold was graded by is the one saved
    with np.load(out / "porosity_map.npz") as npz:
        assert float(np.nanmean(npz["porosity"])) == pytest.approx(
            run["bone"]["porosity_map"]["mean"], abs=1e-6
        )


def test_resolved_recipe_parses_back_to_the_same_options(phantom_run):
    """recipe.toml, applied to the run parser, gives back every option of the run."""
    import argparse

    from scaffold.cli import run as run_command
    from scaffold.pipeline.recipes import apply_recipe

    _, _, out, scan = phantom_run
    run = json.loads((out / "run.json").read_text())
    recipe = tomllib.loads((out / "recipe.toml").read_text())
    assert recipe["input"] == str(scan) and recipe["layers"] == 2 and recipe["voxel"] == 0.25
    parser = argparse.ArgumentParser()
    run_command.add_arguments(parser)
    apply_recipe(parser, out / "recipe.toml", [])
    again = vars(parser.parse_args([]))
    assert again == run["recipe"]["options"]


def test_run_html_embeds_every_figure(phantom_run):
    _, _, out, _ = phantom_run
    html = (out / "report.html").read_text()
    run = json.loads((out / "run.json").read_text())
    assert html.count('src="data:image/png;base64,') == len(run["files"]["figures"])
    assert "achieved vs target porosity per region" in html
    assert "http://" not in html and "https://" not in html  # nothing to fetch


def test_run_report_renders_in_chromium(phantom_run, tmp_path):
    from test_html_report import CHROMIUM, screenshot

    if CHROMIUM is None:
        pytest.skip("chromium is not installed")
    _, _, out, _ = phantom_run
    img = screenshot(out / "report.html", tmp_path)
    assert img.std() > 10  # not blank
    # the key-number tiles (#eef3fb) sit at the top of the page
    tiles = (np.abs(img[:400] - np.array([0xEE, 0xF3, 0xFB])).sum(axis=2) < 6).mean()
    assert tiles > 0.02
    # below the tables, the segmentation figure: black pores of the phantom (text is #1d2330,
    # never black) and the bone tinted salmon
    lower = img[1200:]
    assert (lower.sum(axis=2) < 30).mean() > 0.03
    salmon = np.abs(lower - np.array([255, 163, 151])).max(axis=2) < 25
    assert salmon.mean() > 0.005


def test_run_report_has_the_part_and_the_layers_in_3d(phantom_run, tmp_path):
    """The page holds a WebGL view of the scaffold and one of the toolpath layers, and both
    draw in a real headless browser (``scaffold demo`` makes its page the same way)."""
    import re

    from test_report_3d import drawn_fraction, load_in_browser

    _, _, out, _ = phantom_run
    html = (out / "report.html").read_text()
    specs = re.findall(r'<script type="application/json" id="view3d-spec-\d">(.*?)</script>', html)
    assert [json.loads(s)["kind"] for s in specs] == ["mesh", "lines"]
    plan = json.loads((out / "print-plan.json").read_text())
    assert len(json.loads(specs[1])["data"]["layer_ends"]) == len(plan["layers"]) == 2
    states, shots, errors, fetched = load_in_browser(out / "report.html", tmp_path)
    assert states == ["drawn", "drawn"] and errors == [] and fetched == []
    assert drawn_fraction(shots[0]) > 0.05 and drawn_fraction(shots[1]) > 0.002


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--no-scaffold", "--no-toolpath"], "leave nothing to make"),
        (["--printer", "nope"], "nope"),
        (["--size", "10", "--scale", "2"], "not allowed with argument"),
        (["--surface", "foam"], "unknown surface 'foam'"),
    ],
)
def test_bad_run_options(tmp_path, capsys, extra, message):
    scan = tmp_path / "scan.npz"
    np.savez(scan, data=np.zeros((4, 8, 8), np.uint8), voxel_size_mm=np.ones(3) * 0.1)
    out = tmp_path / "out"
    with pytest.raises(SystemExit) if "--scale" in extra else _nothing():
        status = main(["run", str(scan), "-o", str(out), *extra])
        assert status == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_missing_output_parent(tmp_path, capsys):
    assert main(["run", "x.tif", "-o", str(tmp_path / "a" / "b")]) == 2
    assert "parent folder does not exist" in capsys.readouterr().err


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
