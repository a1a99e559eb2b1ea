"""TOML recipes: any command's options from a file, command line overrides, resolved recipe in
the report, bad keys refused with the valid ones named."""

import json
import tomllib

import pytest

from scaffold.cli import main

RECIPE = """
surface = "gyroid"
kind = "network"
porosity = 0.7
cell-size = 2.5
box = [5, 5, 5]
voxel = 0.25
output = "{out}"
report = "{rep}"
quiet = true
"""


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def _generate_recipe(tmp_path, name="a"):
    out, rep = tmp_path / f"{name}.stl", tmp_path / f"{name}.json"
    recipe = _write(tmp_path / f"{name}.toml", RECIPE.format(out=out, rep=rep))
    return recipe, out, rep


def test_recipe_gives_every_option_and_the_report_records_it(tmp_path):
    recipe, out, rep = _generate_recipe(tmp_path)
    assert main(["generate", str(recipe)]) == 0
    report = json.loads(rep.read_text())
    assert out.is_file()
    assert report["domain"]["size_mm"] == [5.0, 5.0, 5.0]
    assert report["voxel_mm"] == 0.25
    assert report["porosity_target"] == pytest.approx(0.7)
    resolved = report["recipe"]
    assert resolved["source"] == str(recipe)
    opts = resolved["options"]
    assert opts["box"] == [5.0, 5.0, 5.0] and opts["cell_size"] == ["2.5"]
    assert opts["surface"] == "gyroid" and opts["quiet"] is True


def test_command_line_overrides_the_recipe(tmp_path):
    recipe, out, rep = _generate_recipe(tmp_path)
    other = tmp_path / "b.stl"
    # a flag after the recipe wins; so does a member of a mutually exclusive group (--sphere
    # replaces the recipe's --box)
    argv = ["generate", str(recipe), "--porosity", "0.6", "--sphere", "5", "-o", str(other)]
    assert main(argv) == 0
    assert other.is_file() and not out.exists()
    report = json.loads(rep.read_text())
    assert report["porosity_target"] == pytest.approx(0.6)
    assert report["domain"]["shape"] == "sphere"
    assert report["recipe"]["options"]["box"] is None
    assert report["recipe"]["options"]["sphere"] == 5.0


def test_resolved_recipe_reproduces_the_run(tmp_path):
    """The resolved options, dumped as TOML, give the same part again."""
    from scaffold.pipeline.recipes import dump_recipe

    recipe, out, rep = _generate_recipe(tmp_path)
    assert main(["generate", str(recipe), "--porosity", "0.65"]) == 0
    first = json.loads(rep.read_text())
    options = dict(first["recipe"]["options"])
    options.update(output=str(tmp_path / "again.stl"), report=str(tmp_path / "again.json"))
    text = dump_recipe(options, comment="resolved")
    assert tomllib.loads(text) == {k: v for k, v in options.items() if v is not None}
    again = _write(tmp_path / "again.toml", text)
    assert main(["generate", str(again)]) == 0
    second = json.loads((tmp_path / "again.json").read_text())
    for key in ("porosity_target", "porosity_voxel", "triangles", "level", "voxel_mm"):
        assert second[key] == first[key]
    assert (tmp_path / "again.stl").read_bytes() == out.read_bytes()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("cell_sise = 2.5", "unknown key 'cell_sise'"),
        ("box = 10", "box = 10: expected a list of 3 values"),
        ("box = [10, 10]", "box takes 3 values, got 2"),
        ('kind = "foam"', "'foam' is not one of network, sheet"),
        ('voxel = "fine"', "voxel = 'fine': expected a number"),
        ("keep_islands = 1", "expected true or false"),
        ("box = [5, 5, 5]\nsphere = 4", "box and sphere exclude each other"),
        ("surface = [", "not valid TOML"),
    ],
)
def test_bad_recipes_are_one_line_errors(tmp_path, capsys, text, message):
    recipe = _write(tmp_path / "bad.toml", text + f'\noutput = "{tmp_path / "x.stl"}"\n')
    assert main(["generate", str(recipe)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("scaffold generate: error: recipe ")
    assert message in err
    if "unknown key" in message:
        assert "valid keys:" in err and "cell_size" in err and "porosity" in err
    assert not (tmp_path / "x.stl").exists()


def test_missing_recipe_file(tmp_path, capsys):
    assert main(["generate", str(tmp_path / "nope.toml")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_recipe_supplies_a_positional_and_required_options(tmp_path):
    """`scaffold analyze recipe.toml`: the input image comes from the recipe."""
    import numpy as np

    img = np.zeros((6, 20, 20), np.uint8)
    img[:, 5:15, 5:12] = 200  # bone block: BV/TV = 70 / 400
    np.savez(tmp_path / "scan.npz", data=img, voxel_size_mm=np.array([0.01, 0.01, 0.01]))
    rep = tmp_path / "a.json"
    recipe = _write(
        tmp_path / "analyze.toml",
        f'input = "{tmp_path / "scan.npz"}"\nno-thickness = true\nreport = "{rep}"\n'
        "quiet = true\nglcm-angles = [0, 90]\n",
    )
    assert main(["analyze", str(recipe)]) == 0
    report = json.loads(rep.read_text())
    assert report["bv_tv"] == pytest.approx(70 / 400)
    assert report["recipe"]["options"]["glcm_angles"] == [0.0, 90.0]
    assert report["parameters"]["glcm_angles_deg"] == [0.0, 90.0]


def test_repeated_flags_replace_the_recipes_list():
    import argparse

    from scaffold.pipeline.recipes import apply_recipe

    p = argparse.ArgumentParser()
    p.add_argument("--term", type=float, nargs=2, action="append", default=[])
    p.add_argument("--name")
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "r.toml"
        path.write_text("term = [[1, 2], [3, 4]]\n")
        apply_recipe(p, path, ["--term", "5", "6"])
        assert p.parse_args(["--term", "5", "6"]).term == [[5.0, 6.0]]
        p2 = argparse.ArgumentParser()
        p2.add_argument("--term", type=float, nargs=2, action="append", default=[])
        apply_recipe(p2, path, [])
        assert p2.parse_args([]).term == [[1.0, 2.0], [3.0, 4.0]]
