"""``scaffold generate --hex-mesh`` and ``scaffold bionic`` end to end (files, reports, errors)."""

import json
from pathlib import Path

import numpy as np
import pytest

from scaffold.cli import main

DATA = Path(__file__).parent / "data"


def ellipsoid_bone(shape=(40, 44, 56), voxel=0.05, seed=0):
    """Synthetic bone: an ellipsoid with a 2-voxel cortical shell and a trabecular interior
    whose porosity rises along x (smoothed noise thresholded at a varying quantile).
    Returns a uint8 volume (255 = bone) [z, y, x] and its true interior porosity by x-half."""
    from scipy import ndimage

    nz, ny, nx = shape
    z, y, x = np.meshgrid(*(np.arange(n) - (n - 1) / 2 for n in shape), indexing="ij")
    r = np.sqrt((x / (nx / 2 - 2)) ** 2 + (y / (ny / 2 - 2)) ** 2 + (z / (nz / 2 - 2)) ** 2)
    inside = r <= 1.0
    shell = inside & (r > 1.0 - 2.5 / (nz / 2 - 2))
    noise = ndimage.gaussian_filter(np.random.default_rng(seed).normal(size=shape), 2.0)
    t = (x - x.min()) / np.ptp(x)
    porosity = 0.55 + 0.3 * t  # wanted void fraction, rising along x
    # threshold per x column at the quantile that leaves `porosity` as pores
    bone = np.zeros(shape, dtype=bool)
    for k in range(nx):
        col = noise[:, :, k]
        bone[:, :, k] = col > np.quantile(col, porosity[0, 0, k])
    bone = (bone & inside) | shell
    return (bone * 255).astype(np.uint8), voxel


def test_generate_hex_mesh_end_to_end(tmp_path, capsys):
    out, rep = tmp_path / "p.stl", tmp_path / "p.json"
    rc = main(
        [
            "generate",
            "--hex-mesh",
            str(DATA / "hex_perturbed.vtu"),
            "--voxel",
            "0.1",
            "-o",
            str(out),
            "--report",
            str(rep),
        ]
    )
    assert rc == 0 and out.is_file()
    summary = capsys.readouterr().out
    assert "watertight: yes" in summary and "27 elements" in summary
    r = json.loads(rep.read_text())
    assert r["watertight"] and r["bodies"] == 1
    assert r["domain"]["shape"] == "hex-mesh"
    assert len(r["elements"]) == 27
    assert r["element_error_max"] <= 0.015
    # the STL reloads as a closed body of the reported volume
    import trimesh

    tm = trimesh.load(out)
    assert tm.is_watertight
    assert tm.volume == pytest.approx(r["solid_volume_mm3"], rel=1e-4)


def test_generate_hex_mesh_inverted_element_exits_2_without_output(tmp_path, capsys):
    out = tmp_path / "bad.stl"
    rc = main(
        ["generate", "--hex-mesh", str(DATA / "hex_inverted.inp"), "--voxel", "0.1", "-o", str(out)]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1
    assert "element 5 of hex_inverted.inp is inverted" in err[0]
    assert not out.exists()


# corner elements of a lattice whose boundary nodes were moved onto a curved surface are sheared
@pytest.mark.filterwarnings("ignore:.*badly distorted element")
def test_bionic_synthetic_ellipsoid_end_to_end(tmp_path):
    vol, voxel = ellipsoid_bone()
    src = tmp_path / "bone.npy"
    np.save(src, vol)
    out, rep, fig, hexm = (tmp_path / n for n in ("b.stl", "b.json", "b.png", "b.vtu"))
    rc = main(
        [
            "bionic",
            str(src),
            "--voxel-size",
            str(voxel),
            "--elements",
            "5",
            "-o",
            str(out),
            "--report",
            str(rep),
            "--figure",
            str(fig),
            "--hex-mesh-out",
            str(hexm),
            "-q",
        ]
    )
    assert rc == 0
    r = json.loads(rep.read_text())
    assert r["shape"] == "envelope"
    s = r["scaffold"]
    assert s["watertight"] and s["bodies"] == 1
    # the bone's porosity inside its envelope, measured independently here
    from scipy import ndimage

    bone = vol > 127
    envelope = ndimage.binary_fill_holes(bone)
    want = 1.0 - bone[envelope].sum() / envelope.sum()
    assert r["bone"]["porosity"] == pytest.approx(want, abs=0.03)
    # per-element targets follow the bone (rising along x) and are met
    assert r["element_error_max"] <= 0.02
    assert r["comparison"]["element_porosity_correlation"] > 0.9
    assert abs(s["porosity_voxel"] - r["bone"]["porosity"]) < 0.08
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from scaffold.io.hexmesh import read_hex_mesh

    m = read_hex_mesh(hexm)
    assert m.n_elements == r["hex_mesh"]["elements"]
    # boundary nodes were put on the ellipsoid's surface: the mesh's volume is close to it
    from scaffold.mapping.hexmesh import element_volumes

    nz, ny, nx = vol.shape
    ellipsoid = 4 / 3 * np.pi * np.prod([(n / 2 - 2) * voxel for n in (nx, ny, nz)])
    assert element_volumes(m).sum() == pytest.approx(ellipsoid, rel=0.15)


def test_bionic_refuses_a_single_slice(tmp_path, capsys):
    src = tmp_path / "slice.npy"
    np.save(src, (np.random.default_rng(0).random((32, 32)) > 0.5).astype(np.uint8) * 255)
    rc = main(["bionic", str(src), "--voxel-size", "0.05", "-o", str(tmp_path / "x.stl")])
    assert rc == 2
    assert "needs a 3-D CT volume" in capsys.readouterr().err
    assert not (tmp_path / "x.stl").exists()


SHREW = Path(__file__).parents[1] / "scaffold" / "data" / "shrew" / "shrew_trabecular_4.1um.tif"


@pytest.mark.skipif(not SHREW.is_file(), reason="shrew scan not in scaffold/data")
def test_bionic_on_the_shrew_scan_grades_elements_by_pore_size(tmp_path):
    """The real trabecular scan (every 2nd voxel, 8.2 um): a box-shaped scaffold whose element
    sizes follow the bone's local pore size and whose elements meet the bone's local porosity."""
    import tifffile

    vol = tifffile.imread(SHREW)[::2, ::2, ::2]
    src = tmp_path / "shrew.npy"
    np.save(src, vol)
    rep = tmp_path / "s.json"
    args = ["bionic", str(src), "--voxel-size", "0.0082", "--elements", "4", "--voxel", "0.008"]
    rc = main([*args, "-o", str(tmp_path / "s.stl"), "--report", str(rep), "-q"])
    assert rc == 0
    r = json.loads(rep.read_text())
    assert r["shape"] == "box"
    # BV/TV of the scan, measured on the full-resolution data: 0.2935 (shared/data/README.md)
    assert r["bone"]["porosity"] == pytest.approx(1 - 0.2935, abs=0.01)
    assert r["scaffold"]["watertight"] and r["scaffold"]["bodies"] == 1
    assert r["element_error_max"] <= 0.02
    assert r["comparison"]["element_porosity_correlation"] > 0.95
    assert r["comparison"]["element_size_pore_size_correlation"] > 0.5
    assert abs(r["comparison"]["porosity_difference"]) < 0.03
