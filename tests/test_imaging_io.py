"""Image loaders (TIFF, PNG series, DICOM, NRRD, NumPy) and porosity-map files."""

import copy
import pickle
from importlib.resources import files

import numpy as np
import pydicom
import pydicom.data
import pytest
import tifffile

from scaffold.imaging.porosity_map import PorosityMap
from scaffold.imaging.volume import Volume
from scaffold.io.images import load_volume, open_volume
from scaffold.io.maps import load_porosity_map, save_porosity_map

CT_SMALL = pydicom.data.get_testdata_file("CT_small.dcm")
SHREW = files("scaffold") / "data/shrew/shrew_trabecular_4.1um.tif"


def test_shrew_tiff_with_imagej_calibration():
    v = load_volume(SHREW)
    assert v.shape == (115, 114, 114)
    assert v.voxel_size_mm == pytest.approx((0.0041, 0.0041, 0.0041))
    assert set(np.unique(v.data)) == {0, 255}
    assert not v.is_2d


def test_imagej_tiff_in_microns_and_override(tmp_path):
    data = np.arange(3 * 4 * 5, dtype=np.uint16).reshape(3, 4, 5)
    path = tmp_path / "stack.tif"
    tifffile.imwrite(
        path,
        data,
        imagej=True,
        resolution=(1 / 10.0, 1 / 10.0),
        metadata={"spacing": 20.0, "unit": "um"},
    )
    v = load_volume(path)
    np.testing.assert_array_equal(v.data, data)
    assert v.voxel_size_mm == pytest.approx((0.020, 0.010, 0.010))
    assert load_volume(path, voxel_size=(1, 2, 3)).voxel_size_mm == (1.0, 2.0, 3.0)


def test_dicom_slice_in_hounsfield_units():
    v = load_volume(CT_SMALL)
    raw = pydicom.dcmread(CT_SMALL).pixel_array
    assert v.is_2d and v.shape == (1, 128, 128)
    np.testing.assert_array_equal(v.data[0], raw.astype(np.float32) - 1024.0)  # HU = raw - 1024
    assert v.voxel_size_mm[1:] == pytest.approx((0.661468, 0.661468))
    assert v.meta["units"] == "HU"


def _series(folder, positions, *, shuffle=True):
    base = pydicom.dcmread(CT_SMALL)
    raw = base.pixel_array
    folder.mkdir()
    order = list(range(len(positions)))
    if shuffle:
        order = order[::-1]
    for n, i in enumerate(order):
        ds = copy.deepcopy(base)
        ds.ImagePositionPatient = [-158.135803, -179.035797, float(positions[i])]
        ds.SOPInstanceUID = pydicom.uid.generate_uid()
        ds.InstanceNumber = n + 1
        ds.PixelData = (raw + 10 * i).astype(raw.dtype).tobytes()
        ds.save_as(folder / f"im{n:03d}.dcm")


def test_dicom_series_sorted_by_position_with_spacing(tmp_path):
    _series(tmp_path / "ser", [-75.0, -72.5, -70.0, -67.5])
    v = load_volume(tmp_path / "ser")
    assert v.shape == (4, 128, 128)
    assert v.voxel_size_mm == pytest.approx((2.5, 0.661468, 0.661468))
    raw = pydicom.dcmread(CT_SMALL).pixel_array.astype(np.float32)
    for i in range(4):  # slice i (by position) carries +10 i
        np.testing.assert_array_equal(v.data[i], raw + 10 * i - 1024)


def test_dicom_series_with_inconsistent_spacing_is_refused(tmp_path):
    _series(tmp_path / "gap", [-75.0, -72.5, -67.5, -65.0])
    with pytest.raises(ValueError, match="slice spacing is inconsistent"):
        load_volume(tmp_path / "gap")


def test_png_series_natural_order_and_voxel_size_required(tmp_path):
    import imageio.v3 as iio

    folder = tmp_path / "png"
    folder.mkdir()
    for n in range(1, 11):
        iio.imwrite(folder / f"slice{n}.png", np.full((6, 7), n * 20, dtype=np.uint8))
    with pytest.raises(ValueError, match="does not record a voxel size; give it with --voxel-size"):
        load_volume(folder)
    v = load_volume(folder, voxel_size=0.05)
    assert v.shape == (10, 6, 7)
    np.testing.assert_array_equal(
        v.data[:, 0, 0], np.arange(1, 11) * 20
    )  # 1, 2, .. 10, not 1, 10, 2
    g = load_volume(str(folder / "slice*.png"), voxel_size=0.05)
    np.testing.assert_array_equal(g.data, v.data)


def test_nrrd_and_numpy(tmp_path):
    import nrrd

    data = np.random.default_rng(0).integers(0, 255, (4, 5, 6)).astype(np.uint8)
    # NRRD lists per-axis fields fastest axis first: x y z
    nrrd.write(str(tmp_path / "v.nrrd"), data, {"spacings": [0.1, 0.2, 0.3]}, index_order="C")
    v = load_volume(tmp_path / "v.nrrd")
    np.testing.assert_array_equal(v.data, data)
    assert v.voxel_size_mm == pytest.approx((0.3, 0.2, 0.1))
    np.save(tmp_path / "v.npy", data)
    with pytest.raises(ValueError, match="does not record a voxel size"):
        load_volume(tmp_path / "v.npy")
    assert load_volume(tmp_path / "v.npy", voxel_size=0.5).voxel_size_mm == (0.5, 0.5, 0.5)
    np.savez(tmp_path / "v.npz", image=data, voxel_size_mm=[0.3, 0.2, 0.1])
    assert load_volume(tmp_path / "v.npz").voxel_size_mm == pytest.approx((0.3, 0.2, 0.1))


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("missing.tif", None, "no such file or folder"),
        ("scan.xyz", b"hello", "unsupported file type '.xyz'"),
        ("broken.tif", b"not a tiff at all", "not a readable TIFF"),
        ("broken.dcm", b"\0" * 200, "not a readable DICOM"),
        ("broken.png", b"\x89PNG garbage", "not a readable image"),
    ],
)
def test_unreadable_inputs_give_clear_errors(tmp_path, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ValueError, match=message):
        load_volume(path, voxel_size=1.0)


def test_porosity_map_round_trip(tmp_path):
    p = np.random.default_rng(2).random((3, 4, 5)).astype(np.float32)
    p[0, 0, 0] = np.nan
    pm = PorosityMap(
        porosity=p, voxel_size_mm=(0.3, 0.2, 0.1), origin_mm=(1, 2, 3), window_mm=(0.9, 1.0, 1.1)
    )
    out = save_porosity_map(tmp_path / "m.npz", pm, slices=pm)
    back = load_porosity_map(out)
    np.testing.assert_array_equal(back.porosity, p)
    assert back.voxel_size_mm == (0.3, 0.2, 0.1) and back.origin_mm == (1.0, 2.0, 3.0)
    with np.load(out) as z:
        assert {"porosity", "voxel_size_mm", "origin_mm", "porosity_slices"} <= set(z.files)
    np.save(tmp_path / "m.npy", p)
    with pytest.raises(ValueError, match="no voxel size stored"):
        load_porosity_map(tmp_path / "m.npy")
    assert load_porosity_map(tmp_path / "m.npy", voxel_size=0.1).voxel_size_mm == (0.1,) * 3
    np.save(tmp_path / "bad.npy", p * 3)
    with pytest.raises(ValueError, match=r"void fraction in \[0, 1\]"):
        load_porosity_map(tmp_path / "bad.npy", voxel_size=0.1)
    with pytest.raises(ValueError, match="written as .npz"):
        save_porosity_map(tmp_path / "m.txt", pm)
    assert not (tmp_path / "m.txt").exists()


# --- open_volume: lazy, slab by slab, the same array as load_volume for every format ---


def _same_lazily(path, expected=None, **kw):
    """open_volume's slabs (any range, and after pickling) equal load_volume's (and expected)."""
    lazy = open_volume(path, **kw)
    whole = load_volume(path, **kw)
    assert lazy.shape == whole.shape and lazy.dtype == whole.data.dtype
    assert lazy.voxel_size_mm == whole.voxel_size_mm and lazy.meta == whole.meta
    nz = lazy.shape[0]
    ranges = {(0, nz), (0, 1), (nz - 1, nz), (nz // 2, nz), (1, max(2, nz - 1))}
    again = pickle.loads(pickle.dumps(lazy))
    for z0, z1 in sorted(r for r in ranges if 0 <= r[0] < r[1] <= nz):
        np.testing.assert_array_equal(lazy.slab(z0, z1), whole.data[z0:z1])
        np.testing.assert_array_equal(again.slab(z0, z1), whole.data[z0:z1])
    if expected is not None:
        expected = np.asarray(expected)
        np.testing.assert_array_equal(whole.data, expected.reshape(whole.shape))
    return lazy


STACK = np.random.default_rng(5).integers(0, 60000, (6, 5, 7)).astype(np.uint16)


@pytest.mark.parametrize(
    "options",
    [
        {"imagej": True, "metadata": {"axes": "ZYX"}},  # contiguous: memory-mapped
        {"photometric": "minisblack"},
        {"photometric": "minisblack", "byteorder": ">"},
        {"photometric": "minisblack", "compression": "lzw"},  # page by page
        {"photometric": "minisblack", "compression": "zlib", "tile": (16, 16)},
    ],
)
def test_open_volume_tiff_stack(tmp_path, options):
    tifffile.imwrite(tmp_path / "s.tif", STACK, **options)
    lazy = _same_lazily(tmp_path / "s.tif", STACK, voxel_size=0.1)
    assert lazy.dtype == np.uint16


def test_open_volume_tiff_memory_maps_contiguous_and_pages_compressed(tmp_path):
    from scaffold.io.slabs import RawSlabs
    from scaffold.io.tiff import TiffPageSlabs, WholeTiffSlabs

    tifffile.imwrite(tmp_path / "raw.tif", STACK, imagej=True)
    tifffile.imwrite(tmp_path / "lzw.tif", STACK, compression="lzw", photometric="minisblack")
    # four slices in one page (planar samples): nothing to read per slice
    tifffile.imwrite(tmp_path / "planes.tif", STACK[:4], compression="lzw", photometric="rgb")
    assert isinstance(open_volume(tmp_path / "raw.tif", voxel_size=1).reader, RawSlabs)
    assert isinstance(open_volume(tmp_path / "lzw.tif", voxel_size=1).reader, TiffPageSlabs)
    planes = _same_lazily(tmp_path / "planes.tif", STACK[:4], voxel_size=1)
    assert isinstance(planes.reader, WholeTiffSlabs)


def test_open_volume_single_images_and_rgb(tmp_path):
    import imageio.v3 as iio

    grey = STACK[0].astype(np.uint8)
    tifffile.imwrite(tmp_path / "g.tif", grey)
    _same_lazily(tmp_path / "g.tif", grey, voxel_size=1)
    rgb = np.stack([grey, grey // 2, grey // 3], axis=-1)
    tifffile.imwrite(tmp_path / "rgb.tif", rgb, photometric="rgb")
    luma = rgb.astype(np.float64) @ np.array([0.2125, 0.7154, 0.0721])
    assert _same_lazily(tmp_path / "rgb.tif", luma, voxel_size=1).dtype == np.float64
    iio.imwrite(tmp_path / "rgb.png", rgb)
    _same_lazily(tmp_path / "rgb.png", luma, voxel_size=1)


@pytest.mark.parametrize("ext", [".png", ".bmp", ".tif"])
def test_open_volume_slice_folders_and_globs(tmp_path, ext):
    import imageio.v3 as iio

    folder = tmp_path / "slices"
    folder.mkdir()
    stack = (STACK // 256).astype(np.uint8)
    for k, img in enumerate(stack):
        if ext == ".tif":
            tifffile.imwrite(folder / f"s{k + 1}{ext}", img)
        else:
            iio.imwrite(folder / f"s{k + 1}{ext}", img)
    _same_lazily(folder, stack, voxel_size=0.1)
    _same_lazily(str(folder / f"s*{ext}"), stack, voxel_size=0.1)


def test_open_volume_dicom(tmp_path):
    _series(tmp_path / "ser", [-75.0, -72.5, -70.0, -67.5])
    raw = pydicom.dcmread(CT_SMALL).pixel_array.astype(np.int32)
    lazy = _same_lazily(tmp_path / "ser", [raw + 10 * i - 1024 for i in range(4)])
    assert lazy.dtype == np.int32  # 16 stored bits - 1024 can leave int16: exact in int32
    assert lazy.meta["units"] == "HU"
    one = _same_lazily(CT_SMALL, raw - 1024)
    assert one.shape == (1, 128, 128)


def test_dicom_series_headers_only_until_a_slab_is_read(tmp_path, monkeypatch):
    _series(tmp_path / "ser", [0.0, 1.0, 2.0])
    calls = []
    real = pydicom.dcmread

    def spy(path, *args, **kwargs):
        calls.append(bool(kwargs.get("stop_before_pixels")))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(pydicom, "dcmread", spy)
    lazy = open_volume(tmp_path / "ser")
    assert calls and all(calls)  # every file opened so far without its pixels
    assert lazy.slab(1, 2).shape == (1, 128, 128)


@pytest.mark.parametrize("encoding", ["raw", "gzip", "bzip2", "ascii"])
def test_open_volume_nrrd(tmp_path, encoding):
    import nrrd

    data = STACK.astype(np.int16) if encoding != "ascii" else STACK[:2]
    header = {"spacings": [0.1, 0.2, 0.3], "encoding": encoding, "endian": "big"}
    nrrd.write(str(tmp_path / "v.nrrd"), data, header, index_order="C")
    lazy = _same_lazily(tmp_path / "v.nrrd", data)
    assert lazy.voxel_size_mm == pytest.approx((0.3, 0.2, 0.1))
    nrrd.write(str(tmp_path / "d.nhdr"), data, header, detached_header=True, index_order="C")
    _same_lazily(tmp_path / "d.nhdr", data)


def test_open_volume_nifti(tmp_path):
    import nibabel

    xyz = STACK.astype(np.int16).transpose(2, 1, 0)
    for name in ("v.nii", "v.nii.gz"):
        nibabel.save(nibabel.Nifti1Image(xyz, np.diag([-0.5, -0.5, 0.25, 1.0])), tmp_path / name)
        lazy = _same_lazily(tmp_path / name, STACK.astype(np.int16))
        assert lazy.voxel_size_mm == pytest.approx((0.25, 0.5, 0.5))
    nibabel.save(nibabel.Nifti1Image(xyz[:, :, 0], np.eye(4)), tmp_path / "flat.nii")
    assert open_volume(tmp_path / "flat.nii").shape == (1, 5, 7)


def test_open_volume_numpy(tmp_path):
    np.save(tmp_path / "v.npy", STACK)
    np.save(tmp_path / "f.npy", np.asfortranarray(STACK))
    np.save(tmp_path / "b.npy", STACK.astype(">u2"))
    np.save(tmp_path / "two.npy", STACK[0])
    for name in ("v.npy", "f.npy", "b.npy"):
        lazy = _same_lazily(tmp_path / name, STACK, voxel_size=0.1)
        assert lazy.dtype == np.dtype("=u2")
    _same_lazily(tmp_path / "two.npy", STACK[0], voxel_size=0.1)
    np.savez_compressed(
        tmp_path / "v.npz", volume=STACK, voxel_size_mm=[1, 2, 3], origin_mm=[4, 5, 6]
    )
    lazy = _same_lazily(tmp_path / "v.npz", STACK)
    assert lazy.voxel_size_mm == (1.0, 2.0, 3.0) and lazy.origin_mm == (4.0, 5.0, 6.0)


def test_open_volume_real_files():
    lazy = _same_lazily(SHREW)
    assert lazy.dtype == np.uint8 and lazy.shape == (115, 114, 114)


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.uint16, np.float32])
def test_raw_nrrd_written_slab_by_slab_reads_back_the_same(tmp_path, dtype):
    """``scaffold run`` hands a cropped scan to the toolpath stage this way, never whole."""
    from scaffold.imaging.volume import LazyVolume
    from scaffold.io.nrrd_nifti import write_raw_nrrd

    a = (np.random.default_rng(0).random((7, 5, 6)) * 100).astype(dtype)
    lazy = LazyVolume.from_volume(Volume(data=a, voxel_size_mm=(0.03, 0.02, 0.01)))
    path = tmp_path / "x.nrrd"
    write_raw_nrrd(path, lazy, slab_bytes=50)  # several slabs
    back = load_volume(path)
    np.testing.assert_array_equal(back.data, a)
    assert back.data.dtype == a.dtype
    assert back.voxel_size_mm == pytest.approx((0.03, 0.02, 0.01))
