"""``scaffold analyze`` end to end: the shrew micro-CT, a clinical DICOM slice, and bad input."""

import json
import subprocess
import sys
from importlib.resources import files

import numpy as np
import pydicom.data
import pytest

from scaffold.cli import main

SHREW = str(files("scaffold") / "data/shrew/shrew_trabecular_4.1um.tif")
CT_SMALL = pydicom.data.get_testdata_file("CT_small.dcm")
PNG = b"\x89PNG\r\n\x1a\n"


def test_shrew_scan_matches_values_measured_elsewhere(tmp_path, capsys):
    """../shared/data/README.md: BV/TV 0.2935, Euler -19 (26-conn.), one component,
    Tb.Th about 57-61 um and Tb.Sp about 160-164 um (direct, sphere fitting)."""
    rep, fig, pmap = tmp_path / "r.json", tmp_path / "fig", tmp_path / "p.npz"
    rc = main(
        [
            "analyze",
            SHREW,
            "--report",
            str(rep),
            "--figures",
            str(fig),
            "--porosity-map",
            str(pmap),
            "--window",
            "0.1",
        ]
    )
    assert rc == 0
    r = json.loads(rep.read_text())
    assert r["input"]["voxel_size_mm"] == pytest.approx([0.0041] * 3)
    assert r["bv_tv"] == pytest.approx(0.2935, abs=5e-5)
    assert r["porosity"] == pytest.approx(1 - r["bv_tv"])
    assert r["euler_number"] == -19 and r["bone_components"] == 1
    assert r["conn_d_per_mm3"] == pytest.approx(20 / r["tv_mm3"])
    assert 0.057 * 0.99 <= r["tb_th_mm"] <= 0.061 * 1.01
    assert 0.160 * 0.99 <= r["tb_sp_mm"] <= 0.164 * 1.01
    assert r["tb_n_per_mm"] == pytest.approx(1 / (r["tb_th_mm"] + r["tb_sp_mm"]))
    # rod-like bone: the plate model 2 BV/BS is well under the direct thickness
    assert r["tb_th_plate_model_mm"] < 0.8 * r["tb_th_mm"]
    assert 0 <= r["da"] <= 1
    assert r["pore_interconnectivity"]["interconnectivity"] == pytest.approx(1.0)
    assert r["pore_size_mm"]["d50_mm"] > r["tb_th_mm"]
    for key in ("contrast", "entropy", "energy", "correlation"):
        assert len(r["glcm"]["per_slice"][key]) == 115
    assert r["profiles"]["fit_x"]["segments"][0]["start"] == 0
    assert r["skipped"] == {} and r["parameters"]["threshold"] == "otsu"
    names = sorted(p.name for p in fig.iterdir())
    assert names == [
        "porosity_map.png",
        "profiles.png",
        "quantized.png",
        "segmentation.png",
        "thickness.png",
    ]
    assert all((fig / n).read_bytes()[:8] == PNG for n in names)
    with np.load(pmap) as z:
        p = z["porosity"]
        assert p.shape == (115, 114, 114) and z["voxel_size_mm"] == pytest.approx([0.0041] * 3)
        assert z["porosity_slices"].shape == p.shape
    # a 25-voxel window clipped at the edges: its mean is close to the global porosity
    assert float(np.nanmean(p)) == pytest.approx(r["porosity"], abs=0.03)
    out = capsys.readouterr().out
    assert "BV/TV     0.2935" in out and "Tb.Th" in out and "Euler -19" in out


def test_clinical_dicom_slice_runs_the_2d_measures(tmp_path):
    rep, pmap = tmp_path / "ct.json", tmp_path / "ct.npz"
    rc = main(
        [
            "analyze",
            CT_SMALL,
            "--threshold",
            "multi-otsu:3",
            "--report",
            str(rep),
            "--porosity-map",
            str(pmap),
            "--window",
            "5",
            "-q",
            "--figures",
            str(tmp_path / "f"),
        ]
    )
    assert rc == 0
    r = json.loads(rep.read_text())
    assert r["input"]["dimensions"] == 2 and r["input"]["units"] == "HU"
    assert r["input"]["grey_range"][0] >= -1024
    for key in (
        "tb_th_mm",
        "tb_sp_mm",
        "euler_number",
        "conn_d_per_mm3",
        "da",
        "bs_bv_per_mm",
        "pore_size_mm",
        "pore_interconnectivity",
    ):
        assert key not in r
        assert "needs a 3-D volume" in r["skipped"][key]
    assert 0 < r["bv_tv"] < 1 and r["tbv"] == r["bv_tv"]
    assert r["mtpt_mm"]["mean"] > 0 and r["tn"]["per_slice"][0] == len(r["tn_centroids_mm"])
    assert r["glcm"]["energy"] > 0
    with np.load(pmap) as z:
        assert z["porosity"].shape == (1, 128, 128)
        assert z["window_mm"][0] == 0  # in-plane window for one slice
    assert (tmp_path / "f" / "profiles.png").exists()
    assert not (tmp_path / "f" / "thickness.png").exists()


def test_threshold_below_bone_in_hu_is_warned_about():
    from scaffold.imaging.analysis import AnalysisOptions, analyze
    from scaffold.io.images import load_volume

    v = load_volume(CT_SMALL)
    with pytest.warns(UserWarning, match="soft-tissue band"):
        a = analyze(v, AnalysisOptions(threshold="gradient"))
    assert a.report["segmentation"]["threshold"] < 0  # the air / soft-tissue edge
    assert "soft-tissue band" in a.report["warnings"][0]


def test_roi_box_and_mask(tmp_path):
    rep = tmp_path / "r.json"
    assert (
        main(
            [
                "analyze",
                SHREW,
                "--roi-box",
                "10",
                "40",
                "0",
                "60",
                "20",
                "80",
                "--no-thickness",
                "-q",
                "--report",
                str(rep),
            ]
        )
        == 0
    )
    r = json.loads(rep.read_text())
    assert r["input"]["shape_zyx"] == [30, 60, 60]
    assert r["input"]["origin_mm"] == pytest.approx([10 * 0.0041, 0, 20 * 0.0041])
    from scaffold.io.images import load_volume

    box = load_volume(SHREW).data[10:40, 0:60, 20:80] > 127
    assert r["bv_tv"] == pytest.approx(box.mean())
    mask = np.zeros((115, 114, 114), dtype=np.uint8)
    mask[10:40, 0:60, 20:80] = 1
    np.save(tmp_path / "roi.npy", mask)
    rep2 = tmp_path / "r2.json"
    assert (
        main(
            [
                "analyze",
                SHREW,
                "--roi",
                str(tmp_path / "roi.npy"),
                "--no-thickness",
                "-q",
                "--report",
                str(rep2),
            ]
        )
        == 0
    )
    r2 = json.loads(rep2.read_text())
    assert r2["bv_tv"] == pytest.approx(r["bv_tv"]) and r2["euler_number"] == r["euler_number"]


def _bad_series(folder):
    import copy

    base = pydicom.dcmread(CT_SMALL)
    folder.mkdir()
    for n, z in enumerate([0.0, 2.0, 5.0]):
        ds = copy.deepcopy(base)
        ds.ImagePositionPatient = [0.0, 0.0, z]
        ds.SOPInstanceUID = pydicom.uid.generate_uid()
        ds.save_as(folder / f"s{n}.dcm")
    return folder


@pytest.mark.parametrize(
    ("make", "extra", "message"),
    [
        (lambda d: d / "nope.tif", [], "no such file or folder"),
        (lambda d: _write(d / "scan.xyz", b"x"), [], "unsupported file type '.xyz'"),
        (lambda d: _write(d / "bad.tif", b"garbage"), [], "not a readable TIFF"),
        (lambda d: SHREW, ["--threshold", "1e9"], "segmentation is empty"),
        (lambda d: SHREW, ["--threshold", "-5"], "segmentation is all bone"),
        (lambda d: SHREW, ["--threshold", "mean"], "unknown threshold 'mean'; valid: otsu"),
        (lambda d: SHREW, ["--porosity-map", "never-written.npz"], "go together"),
        (lambda d: SHREW, ["--roi-box", "0", "200", "0", "10", "0", "10"], "outside the image"),
        (lambda d: SHREW, ["--glcm-levels", "1"], "--glcm-levels must be an integer 2..256"),
        (lambda d: SHREW, ["--bezier-mse", "0"], "--bezier-mse"),
        (lambda d: _npy(d), [], "does not record a voxel size"),
        (lambda d: _bad_series(d / "ser"), [], "slice spacing is inconsistent"),
    ],
)
def test_bad_input_one_line_exit_2_no_output(tmp_path, capsys, make, extra, message):
    target = make(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    argv = [
        "analyze",
        str(target),
        "--report",
        str(out / "r.json"),
        "--figures",
        str(out / "fig"),
        *extra,
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("scaffold analyze: error:"), err
    assert message in lines[0]
    assert list(out.iterdir()) == []  # no report, no figures, no partial file


def test_bad_input_from_the_shell_has_no_traceback(tmp_path):
    target = _bad_series(tmp_path / "ser")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "scaffold",
            "analyze",
            str(target),
            "--report",
            str(tmp_path / "r.json"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith("scaffold analyze: error:") and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "r.json").exists()


def _write(path, data):
    path.write_bytes(data)
    return path


def _npy(d):
    np.save(d / "v.npy", np.zeros((4, 4, 4)))
    return d / "v.npy"
