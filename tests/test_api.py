"""The public Python API (``import scaffold``): the issue's examples as written, results checked
against answers found another way (trimesh, scikit-image, SciPy, the analytic modulus of a solid
block, the G-code simulator)."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

import scaffold

SHREW = Path(scaffold.__file__).parent / "data" / "shrew" / "shrew_trabecular_4.1um.tif"


@pytest.fixture(scope="module")
def scan_dir(tmp_path_factory):
    """A folder holding the shipped scan as ``scan.tif`` (the issue's file name)."""
    folder = tmp_path_factory.mktemp("scan")
    shutil.copy(SHREW, folder / "scan.tif")
    return folder


@pytest.fixture(scope="module")
def small():
    """A 5 mm gyroid cube, coarse: what most tests need of a Scaffold."""
    return scaffold.generate(box=5, grid=40)


def test_import_is_cheap_and_the_front_door_is_complete():
    code = (
        "import sys, scaffold; "
        "print(sorted(m for m in ('numpy', 'warp', 'trimesh', 'skimage', 'scaffold.api.functions') "
        "if m in sys.modules)); print(scaffold.__all__)"
    )
    root = Path(scaffold.__file__).resolve().parent.parent  # this checkout's package
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=root
    )
    loaded, names = out.stdout.splitlines()
    assert loaded == "[]"
    for name in ("generate", "analyze", "toolpath", "mechanics", "stream", "load_volume",
                 "Scaffold", "Analysis", "PrintProgram", "Stiffness"):  # fmt: skip
        assert name in names and name in scaffold.__all__
        assert getattr(scaffold, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        scaffold.nope  # noqa: B018


def test_modules_of_the_same_name_stay_modules_and_the_names_stay_callable():
    """``scaffold.mechanics`` is a package too: importing its modules keeps the API call working.
    ``scaffold.generate`` is the API function only; the library function of specs lives in
    :mod:`scaffold.generation.generate`."""
    import inspect

    import scaffold.generation.generate as g
    import scaffold.mechanics.elasticity  # noqa: F401

    assert callable(scaffold.generate) and callable(scaffold.mechanics)
    assert scaffold.generate is scaffold.api.functions.generate and hasattr(g, "LABEL_ON_DEVICE")
    assert g.generate is not scaffold.generate  # the library function of specs
    params = inspect.signature(scaffold.generate).parameters
    assert params["porosity"].default == 0.7 and params["device"].default == "cpu"
    assert "voxel" in inspect.signature(scaffold.mechanics).parameters


def test_generate_as_in_the_issue(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    s = scaffold.generate(surface="gyroid", kind="network", porosity=0.7, cell_size=2.5,
                          box=(10, 10, 10), grid=96, device="cpu")  # fmt: skip
    assert isinstance(s, scaffold.Scaffold)
    assert abs(s.report["porosity_voxel"] - 0.7) <= 0.005
    s.save("part.stl")
    mesh = trimesh.load(tmp_path / "part.stl")
    assert mesh.is_watertight and len(mesh.faces) == s.report["triangles"]
    assert mesh.volume == pytest.approx(s.report["solid_volume_mm3"], rel=1e-4)
    # Cavalieri: the mean section area times the height is the solid volume
    zs = np.linspace(0.05, 9.95, 15)
    areas = [s.section(z).area for z in zs]
    assert np.mean(areas) * 10.0 == pytest.approx(s.report["solid_volume_mm3"], rel=0.03)
    assert s.section(20.0).is_empty


def test_save_by_extension_and_trimesh(small, tmp_path):
    tm = small.to_trimesh()
    assert isinstance(tm, trimesh.Trimesh) and tm.is_watertight
    for ext in (".ply", ".obj", ".3mf", ".glb"):
        back = trimesh.load(small.save(tmp_path / f"p{ext}"), force="mesh")
        scale = 1000.0 if ext == ".glb" else 1.0  # glTF is in metres
        assert back.volume * scale**3 == pytest.approx(tm.volume, rel=1e-4), ext
    report = json.loads(small.save(tmp_path / "p.json").read_text())
    assert report["triangles"] == small.report["triangles"]
    with pytest.raises(ValueError, match="unknown mesh extension; valid: .stl, .ply"):
        small.save(tmp_path / "p.xyz")
    assert not (tmp_path / "p.xyz").exists()


def test_generate_options_and_errors():
    s = scaffold.generate(cylinder=(6, 4), porosity="linear:z:0.6:0.8", voxel=0.1,
                          device="auto")  # fmt: skip
    assert s.report["domain"]["shape"] == "cylinder" and s.report["device"] == "cpu"
    assert s.report["grading"]["porosity"].startswith("linear")
    with pytest.raises(ValueError, match="unknown surface 'nope'; valid: gyroid"):
        scaffold.generate(surface="nope")
    with pytest.raises(ValueError, match="give one domain, not box and sphere"):
        scaffold.generate(box=5, sphere=5)
    with pytest.raises(ValueError, match="voxel or grid, not both"):
        scaffold.generate(box=5, voxel=0.1, grid=40)
    with pytest.raises(ValueError, match="cuda:7"):
        scaffold.generate(box=5, grid=40, device="cuda:7")


def test_analyze_as_in_the_issue(scan_dir, monkeypatch):
    """BV/TV is the fraction of voxels above scikit-image's Otsu threshold."""
    from skimage.filters import threshold_otsu

    monkeypatch.chdir(scan_dir)
    a = scaffold.analyze(scaffold.load_volume("scan.tif"))
    data = scaffold.load_volume("scan.tif").data
    assert a["bv_tv"] == pytest.approx(float((data > threshold_otsu(data)).mean()), abs=2e-3)
    assert a.voxel_size_mm == pytest.approx((0.0041,) * 3)  # from the file
    assert "tb_th_mm" in a and a["tb_th_mm"] > 0 and a["porosity"] == 1 - a["bv_tv"]
    assert a.maps["bone"].shape == data.shape[1:] and a.maps["thickness_mm"] is not None
    # the same scan by path (opened lazily) gives the same answers
    b = scaffold.analyze(scan_dir / "scan.tif", thickness=False)
    assert b["bv_tv"] == a["bv_tv"]


def _blobs(shape=(24, 28, 32), seed=1):
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    grey = ndimage.gaussian_filter(rng.random(shape), 2.0)
    return (255 * (grey - grey.min()) / (grey.max() - grey.min())).astype(np.uint8)


def test_porosity_map_is_the_windowed_pore_fraction():
    """Against SciPy: the pore fraction in a (2h+1)^3 box clipped at the volume's edges."""
    from scipy import ndimage

    grey = _blobs()
    a = scaffold.analyze(grey, voxel_size=0.1, threshold=128, thickness=False)
    pm = a.porosity_map(0.5)  # h = round(0.5 / 0.2) = 2 voxels: a 5-voxel window
    pores = (grey <= 128).astype(float)
    ones = np.ones_like(pores)
    want = ndimage.uniform_filter(pores, 5, mode="constant") / ndimage.uniform_filter(
        ones, 5, mode="constant"
    )
    np.testing.assert_allclose(pm.porosity, want, atol=1e-5)
    assert a.porosity_map(0.5) is pm  # kept
    assert pm.window_mm == pytest.approx((0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="carries no voxel size"):
        scaffold.analyze(grey)


def test_graded_scaffold_from_a_porosity_map():
    grey = _blobs()
    a = scaffold.analyze(grey, voxel_size=0.1, threshold=110, thickness=False)
    pm = a.porosity_map(0.8)
    s = scaffold.generate(porosity=pm, map_scale=4.0, cell_size=2.5, voxel=0.1)
    # the map's box times the scale: (x, y, z) = (32, 28, 24) voxels of 0.4 mm
    assert s.report["domain"]["size_mm"] == pytest.approx([12.8, 11.2, 9.6])
    clipped = np.clip(np.nan_to_num(pm.porosity, nan=np.nanmean(pm.porosity)), 0.4, 0.9)
    assert s.report["porosity_target"] == pytest.approx(clipped.mean(), abs=0.01)
    assert abs(s.report["porosity_voxel"] - s.report["porosity_target"]) <= 0.005


def test_toolpath_as_in_the_issue(scan_dir, monkeypatch):
    from scaffold.io.toolpath import read_toolpath_json
    from scaffold.printer.gcode import read_header

    monkeypatch.chdir(scan_dir)
    p = scaffold.toolpath("scan.tif", nozzle=0.25, layers=2, scale=40)
    assert isinstance(p.gcode, str) and read_header(p.gcode)["profile"] == "marlin-pneumatic"
    assert "plan" not in vars(p)  # the JSON plan is built when first asked for, then kept
    assert p.report["layers"] == 2 and len(p.plan["layers"]) == 2
    assert p.plan is p.plan and p.plan["meta"]["profile"] == "marlin-pneumatic"
    check = p.verify()
    assert check["ok"], check["errors"]
    assert p.save("part.gcode").read_text() == p.gcode
    assert read_toolpath_json(p.save("part-plan.json"))["diameter_mm"] == 0.25
    with pytest.raises(ValueError, match="saved as G-code"):
        p.save("part.txt")
    # the command line writes the same bytes
    from scaffold.cli import main

    assert main(["toolpath", "scan.tif", "--nozzle", "0.25", "--layers", "2", "--scale", "40",
                 "-o", "cli.gcode", "--plan", "cli-plan.json", "-q"]) == 0  # fmt: skip
    assert (scan_dir / "cli.gcode").read_text() == p.gcode
    assert (scan_dir / "cli-plan.json").read_bytes() == (scan_dir / "part-plan.json").read_bytes()
    # and a virtual printer runs every line of it
    job = scaffold.stream(p, "virtual")
    assert job["finished"] and job["printer"] == "marlin-pneumatic"


def test_toolpath_refusals(scan_dir):
    with pytest.raises(ValueError, match="--nozzle must be a positive number"):
        scaffold.toolpath(scan_dir / "scan.tif", nozzle=-1)
    with pytest.raises(ValueError, match="unknown|not found|profile"):
        scaffold.toolpath(scan_dir / "scan.tif", nozzle=0.25, printer="no-such-printer")


def test_mechanics_of_a_saved_mesh_reads_glb_in_mm(small, tmp_path):
    """The same scaffold from its STL and from its GLB (metres in the file): the same model."""
    a = scaffold.mechanics(small.save(tmp_path / "p.stl"), voxel=0.25, drop_islands=True)
    b = scaffold.mechanics(small.save(tmp_path / "p.glb"), voxel=0.25, drop_islands=True)
    assert a.report["model"]["shape_zyx"] == b.report["model"]["shape_zyx"] == [20, 20, 20]
    assert b.youngs_modulus_mpa == pytest.approx(a.youngs_modulus_mpa, rel=1e-6)


def test_mechanics_as_in_the_issue(small):
    # 8 voxels per 2.5 mm cell: coarse, and said twice (cells and struts under-resolved)
    with pytest.warns(UserWarning, match="voxels per cell"):
        with pytest.warns(UserWarning, match="under 2 voxels across"):
            k = scaffold.mechanics(small, voxel=0.3125)
    assert isinstance(k, scaffold.Stiffness)
    assert k.report["model"]["shape_zyx"] == [16, 16, 16]
    assert 0 < k.youngs_modulus_mpa < 110e3 * k.relative_density  # below the Voigt bound
    assert k.report["youngs_modulus_mpa"] == k.youngs_modulus_mpa


def test_mechanics_of_a_solid_block_is_its_material(device):
    """Frictionless platens on a solid block: uniform uniaxial stress, E exactly the material's;
    a Warp array's device is used."""
    import warp as wp

    from scaffold.runtime.device import warp

    warp()
    solid = wp.array(np.ones((6, 5, 4), dtype=np.uint8), dtype=wp.uint8, device=device)
    k = scaffold.mechanics(solid, voxel=0.5, material="E=1000,nu=0.3", progress=False)
    assert k.youngs_modulus_mpa == pytest.approx(1000.0, rel=1e-5)
    assert k.result.device == device
    assert k.report["relative_density"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="needs voxel"):
        scaffold.mechanics(np.ones((4, 4, 4), bool))


def test_results_render_as_html_cards(small, scan_dir):
    a = scaffold.analyze(scan_dir / "scan.tif", thickness=False)
    p = scaffold.toolpath(scan_dir / "scan.tif", nozzle=0.25, layers=2, scale=40)
    k = scaffold.mechanics(np.ones((4, 4, 4), bool), voxel=0.5, material="E=1000,nu=0.3")
    for result, words, figure in (
        (small, ("Scaffold", "porosity voxel", f"{small.report['porosity_voxel']:.4g}"), "<svg"),
        (a, ("Analysis", "BV/TV", f"{a['bv_tv']:.4g}"), "data:image/png;base64,"),
        (p, ("PrintProgram", "layers", "marlin-pneumatic"), "<polyline"),
        (k, ("Stiffness", "E [MPa]", "1000"), "data:image/png;base64,"),
    ):
        html = result._repr_html_()
        for word in words:
            assert word in html, (type(result).__name__, word)
        assert figure in html and "<script" not in html and "<table" in html
        assert type(result).__name__ in repr(result)


def test_progress_callbacks_see_the_stages():
    seen = []
    scaffold.generate(box=5, grid=40, progress=seen.append)
    assert seen == ["calibrate", "field", "mesh", "measure"]
    counts = []
    scaffold.analyze(_blobs(), voxel_size=0.1, thickness=False,
                     progress=lambda *a: counts.append(a))  # fmt: skip
    assert ("measures", 0, 1) in counts and ("measures", 1, 1) in counts


def test_report_page_holds_each_result_and_the_views(small, tmp_path):
    import re

    k = scaffold.mechanics(np.ones((4, 4, 4), bool), voxel=0.5, material="E=1000,nu=0.3")
    r = scaffold.report(small, k, title="two results")
    kinds = re.findall(
        r'<script type="application/json" id="view3d-spec-\d">\{"kind":"(\w+)"', r.html
    )
    assert kinds == ["mesh"]  # the scaffold's; a stiffness has no 3-D view
    assert "<h2>Scaffold</h2>" in r.html and "<h2>Stiffness</h2>" in r.html
    assert "1,000 MPa" in r.html  # the key number
    assert r.save(tmp_path / "r.html").read_text() == r.html
    with pytest.raises(ValueError, match="saved as .html"):
        r.save(tmp_path / "r.pdf")
    with pytest.raises(TypeError, match="got dict"):
        scaffold.report({"a": 1})


def test_progress_bars_are_tqdm_auto(monkeypatch):
    """Bars come from tqdm.auto (a widget in Jupyter), shown only where the output is a
    terminal or a notebook (``disable=None``), and not at all with ``progress=False``."""
    import tqdm.auto

    made = []

    class Recorder:
        def __init__(self, **kwargs):
            made.append(kwargs)
            self.n = 0

        def update(self, n):
            self.n += n

        def set_description(self, text):
            made[-1].setdefault("stages", []).append(text)

        def refresh(self):
            pass

        def close(self):
            made[-1]["closed"] = True

    monkeypatch.setattr(tqdm.auto, "tqdm", Recorder)
    scaffold.generate(box=5, grid=40)
    assert made[-1]["disable"] is None and made[-1]["closed"]
    assert made[-1]["stages"] == ["calibrate", "field", "mesh", "measure"]
    count = len(made)
    scaffold.generate(box=5, grid=40, progress=False)
    assert len(made) == count
