"""Scanner exports as users bring them (issue 16, items 1-7), and bad input; each on such a file."""

import copy
import pickle
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pydicom
import pydicom.data
import pytest
import tifffile
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

from scaffold.io.images import load_volume, open_volume

CT_SMALL = pydicom.data.get_testdata_file("CT_small.dcm")
DATA = Path("/work/shared/data")
ENHANCED_CT = "1.2.840.10008.5.1.4.1.1.2.1"


def _tiny_series(folder, positions, *, iop=None, size=8, names=None):
    """A DICOM CT series cut from CT_small: slice i at z = positions[i] mm carries raw + i."""
    base = pydicom.dcmread(CT_SMALL)
    raw = base.pixel_array[:size, :size]
    folder.mkdir()
    for i, z in enumerate(positions):
        ds = copy.deepcopy(base)
        ds.Rows = ds.Columns = size
        ds.ImagePositionPatient = [0.0, 0.0, z]
        if iop is not None and i in iop:
            ds.ImageOrientationPatient = iop[i]
        ds.SOPInstanceUID = generate_uid()
        ds.InstanceNumber = i + 1
        ds.PixelData = (raw + i).astype(raw.dtype).tobytes()
        ds.save_as(folder / (names[i] if names else f"im{i:03d}.dcm"))
    return raw


# --- 1. DICOM gap tolerance is relative only ---


@pytest.mark.parametrize("dz", [0.0005, 0.001, 0.002, 0.0082])
def test_dicom_series_with_a_missing_slice_is_refused_at_micron_spacing(tmp_path, dz):
    z = [k * dz for k in (0, 1, 2, 4, 5)]  # slice 3 missing
    _tiny_series(tmp_path / "ser", z)
    with pytest.raises(
        ValueError, match=r"slice spacing is inconsistent.*im002\.dcm to im003\.dcm"
    ):
        open_volume(tmp_path / "ser")


def test_dicom_series_at_micron_spacing_is_read(tmp_path):
    raw = _tiny_series(tmp_path / "ser", [k * 0.001 for k in (3, 0, 2, 1)])
    v = load_volume(tmp_path / "ser")
    assert v.voxel_size_mm == pytest.approx((0.001, 0.661468, 0.661468))
    # slice at z = k um is file (3, 0, 2, 1).index(k), which carries raw + that index
    for k, i in enumerate((1, 3, 2, 0)):
        np.testing.assert_array_equal(v.data[k], raw.astype(np.int32) + i - 1024)


# --- 2. enhanced (multi-frame) DICOM ---


def _enhanced_ct(path, raw, *, spacing=(0.5, 0.25, 0.125), order=None, intercept=-1024):
    """An enhanced CT: frames stored in ``order``, positions and spacing in functional groups."""
    nz, ny, nx = raw.shape
    order = list(range(nz)) if order is None else list(order)
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = ENHANCED_CT
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = ENHANCED_CT
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "CT"
    ds.Rows, ds.Columns, ds.NumberOfFrames = ny, nx, nz
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
    measures = Dataset()
    measures.PixelSpacing = [spacing[1], spacing[2]]
    measures.SliceThickness = spacing[0]
    orientation = Dataset()
    orientation.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
    values = Dataset()
    values.RescaleSlope, values.RescaleIntercept, values.RescaleType = 1, intercept, "HU"
    shared = Dataset()
    shared.PixelMeasuresSequence = Sequence([measures])
    shared.PlaneOrientationSequence = Sequence([orientation])
    shared.PixelValueTransformationSequence = Sequence([values])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    frames = []
    for k in order:
        position = Dataset()
        position.ImagePositionPatient = [0.0, 0.0, 10.0 + k * spacing[0]]
        frame = Dataset()
        frame.PlanePositionSequence = Sequence([position])
        frames.append(frame)
    ds.PerFrameFunctionalGroupsSequence = Sequence(frames)
    ds.PixelData = raw[order].astype(np.uint16).tobytes()
    ds.save_as(path, enforce_file_format=True)


def test_enhanced_multiframe_dicom_voxel_size_and_frame_order(tmp_path):
    raw = np.random.default_rng(1).integers(0, 4096, (5, 6, 7)).astype(np.uint16)
    _enhanced_ct(tmp_path / "e.dcm", raw, order=[2, 0, 4, 1, 3])
    lazy = open_volume(tmp_path / "e.dcm")
    assert lazy.shape == (5, 6, 7) and lazy.dtype == np.int16  # 12 bits - 1024 fits int16
    assert lazy.voxel_size_mm == pytest.approx((0.5, 0.25, 0.125))
    assert lazy.meta["units"] == "HU" and lazy.meta["frames"] == 5
    np.testing.assert_array_equal(lazy.load().data, raw.astype(np.int32) - 1024)
    np.testing.assert_array_equal(lazy.slab(1, 3), raw[1:3].astype(np.int32) - 1024)
    again = pickle.loads(pickle.dumps(lazy))
    np.testing.assert_array_equal(again.slab(4, 5), raw[4:5].astype(np.int32) - 1024)


def test_enhanced_dicom_frames_unevenly_spaced_are_named(tmp_path):
    raw = np.zeros((4, 3, 3), np.uint16)
    _enhanced_ct(tmp_path / "e.dcm", raw)
    ds = pydicom.dcmread(tmp_path / "e.dcm")
    ds.PerFrameFunctionalGroupsSequence[3].PlanePositionSequence[0].ImagePositionPatient = [
        0.0,
        0.0,
        12.0,
    ]
    ds.save_as(tmp_path / "e.dcm")
    with pytest.raises(ValueError, match=r"spacing is inconsistent.*frame 3 to frame 4"):
        open_volume(tmp_path / "e.dcm")


def test_real_functional_group_dicom_reads_its_voxel_size():
    # a real file (pydicom's test data): a segmentation whose spacing is only in the
    # SharedFunctionalGroupsSequence's PixelMeasuresSequence
    path = pydicom.data.get_testdata_file("liver_1frame.dcm")
    v = load_volume(path)
    assert v.shape == (1, 512, 512)
    assert v.voxel_size_mm == pytest.approx((1.0, 0.810547, 0.810547))
    np.testing.assert_array_equal(v.data[0], pydicom.dcmread(path).pixel_array)


# --- 3. SkyScan / NRecon reconstruction folder ---

_LOG = """[System]
Scanner=Skyscan1272
[Acquisition]
Image Pixel Size (um)=9.000000
[Reconstruction]
Reconstruction Program=NRecon
Pixel Size (um)=4.500000
Result File Type=BMP
Filename Prefix=bone_rec
"""


def test_skyscan_folder_slices_and_log_voxel_size(tmp_path):
    import imageio.v3 as iio

    folder = tmp_path / "bone_Rec"
    folder.mkdir()
    stack = np.random.default_rng(2).integers(0, 255, (4, 6, 7)).astype(np.uint8)
    for k, img in enumerate(stack):
        iio.imwrite(folder / f"bone_rec{k + 600:08d}.bmp", img)
    iio.imwrite(folder / "bone_rec_spr.bmp", np.zeros((3, 3), np.uint8))
    (folder / "bone_rec.log").write_text(_LOG)
    (folder / "bone_rec.csv").write_text("a,b\n")
    (folder / "bone__rec_voi.txt").write_text("voi\n")
    lazy = open_volume(folder)
    assert lazy.voxel_size_mm == pytest.approx((0.0045,) * 3)  # not 9 um (the projections)
    assert lazy.meta["format"] == "skyscan bmp" and lazy.meta["skyscan_log"] == "bone_rec.log"
    np.testing.assert_array_equal(lazy.load().data, stack)
    np.testing.assert_array_equal(lazy.slab(2, 4), stack[2:4])
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(lazy)).slab(1, 2), stack[1:2])
    for pattern in ("bone_rec0*.bmp", "bone_rec*.bmp"):  # a glob of the slices (or with _spr)
        g = open_volume(str(folder / pattern))
        assert g.voxel_size_mm == pytest.approx((0.0045,) * 3) and g.shape == (4, 6, 7)


def test_skyscan_folder_without_log_needs_a_voxel_size(tmp_path):
    import imageio.v3 as iio

    folder = tmp_path / "rec"
    folder.mkdir()
    for k in range(3):
        iio.imwrite(folder / f"s_rec{k:04d}.bmp", np.full((4, 5), k, np.uint8))
    iio.imwrite(folder / "s_rec_spr.bmp", np.zeros((3, 3), np.uint8))
    with pytest.raises(ValueError, match="does not record a voxel size"):
        open_volume(folder)
    assert open_volume(folder, voxel_size=0.01).shape == (3, 4, 5)


# --- 4. codec-compressed TIFF ---


@pytest.mark.parametrize("compression", ["lzw", "zlib", "zstd"])
def test_codec_compressed_tiff_stack(tmp_path, compression):
    data = np.random.default_rng(3).integers(0, 4000, (5, 6, 7)).astype(np.uint16)
    tifffile.imwrite(
        tmp_path / "c.tif",
        data,
        compression=compression,
        resolution=(1 / 0.01, 1 / 0.01),
        resolutionunit="CENTIMETER",
    )
    with pytest.warns(UserWarning, match="no slice spacing"):
        lazy = open_volume(tmp_path / "c.tif")
    assert lazy.voxel_size_mm == pytest.approx((0.1, 0.1, 0.1))
    np.testing.assert_array_equal(lazy.slab(0, 5), data)
    np.testing.assert_array_equal(lazy.slab(3, 4), data[3:4])


def test_imagecodecs_is_a_core_dependency():
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    deps = [d.split(">")[0].split("=")[0].strip() for d in pyproject["project"]["dependencies"]]
    assert "imagecodecs" in deps
    extras = pyproject["project"]["optional-dependencies"]
    assert any(d.startswith("nibabel") for d in extras["nifti"])


# --- 5. ImageJ units written as \u00B5m, µm, micron ---


@pytest.mark.parametrize("unit", ["\\u00B5m", "\\u00b5m", "\u00b5m", "\u03bcm", "micron", "um"])
def test_imagej_micron_units(tmp_path, unit):
    data = np.zeros((3, 4, 5), np.uint8)
    desc = f"ImageJ=1.54f\nimages=3\nslices=3\nunit={unit}\nspacing=2.0\nloop=false\n"
    tifffile.imwrite(
        tmp_path / "u.tif",
        data,
        photometric="minisblack",
        resolution=(0.5, 0.5),
        description=desc.encode("utf-8"),
    )
    assert open_volume(tmp_path / "u.tif").voxel_size_mm == pytest.approx((0.002, 0.002, 0.002))


# --- 6. x/y resolution without z spacing ---


def test_tiff_without_z_spacing_warns_and_says_so(tmp_path):
    data = np.zeros((3, 4, 5), np.uint8)
    tifffile.imwrite(
        tmp_path / "xy.tif", data, imagej=True, resolution=(0.25, 0.25), metadata={"unit": "um"}
    )
    with pytest.warns(UserWarning, match="no slice spacing; z is taken equal to x"):
        v = load_volume(tmp_path / "xy.tif")
    assert v.voxel_size_mm == pytest.approx((0.004, 0.004, 0.004))
    assert v.meta["z_spacing"] == "assumed equal to x (not in the file)"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        given = load_volume(tmp_path / "xy.tif", voxel_size=(0.01, 0.004, 0.004))
        assert "z_spacing" not in given.meta
        tifffile.imwrite(
            tmp_path / "one.tif",
            data[0],
            imagej=True,
            resolution=(0.25, 0.25),
            metadata={"unit": "um"},
        )
        assert "z_spacing" not in load_volume(tmp_path / "one.tif").meta  # 2-D: z unused


def test_tiff_slice_series_without_z_spacing_warns(tmp_path):
    folder = tmp_path / "slices"
    folder.mkdir()
    for k in range(3):
        tifffile.imwrite(
            folder / f"z{k}.tif",
            np.full((4, 5), k, np.uint8),
            resolution=(1 / 0.002, 1 / 0.002),
            resolutionunit="CENTIMETER",
        )
    with pytest.warns(UserWarning, match="no slice spacing"):
        v = load_volume(folder)
    assert v.voxel_size_mm == pytest.approx((0.02, 0.02, 0.02))
    assert v.meta["z_spacing"].startswith("assumed")


# --- 7. NIfTI, and NRRD/NIfTI oriented alike ---


def _phantom():
    return np.arange(3 * 4 * 5, dtype=np.int16).reshape(3, 4, 5) * 7 - 50


def test_nrrd_and_nifti_with_flipped_directions_give_the_same_array(tmp_path):
    import nibabel
    import nrrd

    v = _phantom()  # [z, y, x], index increasing toward left, posterior, superior
    # NRRD in LPS with x stored reversed (direction -x)
    nrrd.write(
        str(tmp_path / "lps.nrrd"),
        v[:, :, ::-1].copy(),
        {
            "space": "left-posterior-superior",
            "space directions": [[-0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.3]],
        },
        index_order="C",
    )
    # NRRD in RAS with y stored reversed: RAS +y is LPS -y... so a stored-reversed y axis
    # points toward RAS +y; x points toward LPS +x = RAS -x
    nrrd.write(
        str(tmp_path / "ras.nrrd"),
        v[:, ::-1, :].copy(),
        {
            "space": "right-anterior-superior",
            "space directions": [[-0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.3]],
        },
        index_order="C",
    )
    # NIfTI (RAS affine), y and z stored reversed; nibabel's array is indexed [x, y, z]
    affine = np.diag([-0.1, 0.2, -0.3, 1.0])
    stored = v[::-1, ::-1, :].transpose(2, 1, 0)
    nibabel.save(nibabel.Nifti1Image(stored, affine), tmp_path / "v.nii.gz")
    nibabel.save(nibabel.Nifti1Image(stored, affine), tmp_path / "v.nii")
    for name in ("lps.nrrd", "ras.nrrd", "v.nii.gz", "v.nii"):
        lazy = open_volume(tmp_path / name)
        assert lazy.voxel_size_mm == pytest.approx((0.3, 0.2, 0.1)), name
        assert "LPS" in lazy.meta["orientation"], name
        np.testing.assert_array_equal(lazy.load().data, v, err_msg=name)
        np.testing.assert_array_equal(lazy.slab(1, 2), v[1:2], err_msg=name)
    assert "axes reversed: x" in open_volume(tmp_path / "lps.nrrd").meta["orientation"]
    assert "axes reversed: z, y" in open_volume(tmp_path / "v.nii").meta["orientation"]


def test_nifti_scaling_and_units(tmp_path):
    import nibabel

    raw = np.arange(2 * 3 * 4, dtype=np.int16).reshape(4, 3, 2)  # [x, y, z]
    img = nibabel.Nifti1Image(raw, np.diag([-0.5, -0.5, 0.5, 1.0]))
    img.header.set_xyzt_units("micron")
    img.header.set_slope_inter(1.0, -1024.0)
    nibabel.save(img, tmp_path / "s.nii")
    lazy = open_volume(tmp_path / "s.nii")
    assert lazy.dtype == np.int32  # int16 - 1024 can leave int16
    assert lazy.voxel_size_mm == pytest.approx((5e-4,) * 3)
    np.testing.assert_array_equal(lazy.load().data, raw.transpose(2, 1, 0).astype(int) - 1024)
    img.header.set_slope_inter(0.5, 0.25)
    nibabel.save(img, tmp_path / "f.nii")
    f = load_volume(tmp_path / "f.nii")
    assert f.data.dtype == np.float32
    np.testing.assert_allclose(f.data, raw.transpose(2, 1, 0) * 0.5 + 0.25)


@pytest.mark.skipif(not (DATA / "ibsi-phantom").is_dir(), reason="shared data not present")
def test_real_nifti_ibsi_phantom():
    v = load_volume(DATA / "ibsi-phantom/phantom.nii.gz")
    with np.load(DATA / "ibsi-phantom/phantom.npz") as z:
        image = z["image"]  # NIfTI axis order (x, y, z)
    assert v.voxel_size_mm == pytest.approx((2.0, 2.0, 2.0))
    assert v.data.dtype == np.int16
    # its affine is diag(-2, -2, 2) in RAS: +x, +y, +z in LPS, so nothing is reversed
    np.testing.assert_array_equal(v.data, image.transpose(2, 1, 0))


@pytest.mark.skipif(not (DATA / "shrew").is_dir(), reason="shared data not present")
def test_real_nrrd_shrew_equals_its_tiff():
    nrrd_v = open_volume(DATA / "shrew/Shrew.nrrd")
    tiff_v = open_volume(DATA / "shrew/shrew_trabecular_4.1um.tif")
    assert nrrd_v.shape == tiff_v.shape == (115, 114, 114)
    assert nrrd_v.voxel_size_mm == pytest.approx(tiff_v.voxel_size_mm)
    np.testing.assert_array_equal(nrrd_v.slab(40, 60), tiff_v.slab(40, 60))


# --- bad input: one-line errors naming what was wrong ---


def _pngs(folder, sizes):
    import imageio.v3 as iio

    folder.mkdir()
    for n, shape in sizes.items():
        iio.imwrite(folder / f"slice{n}.png", np.full(shape, n, np.uint8))


def test_mixed_slice_sizes_name_the_odd_slices(tmp_path):
    _pngs(tmp_path / "p", {1: (6, 7), 2: (6, 7), 3: (5, 7), 4: (6, 7), 5: (6, 8)})
    with pytest.raises(ValueError, match="differ in size") as err:
        open_volume(tmp_path / "p", voxel_size=0.1)
    msg = str(err.value)
    assert "slice3.png is 5 x 7" in msg and "slice5.png is 6 x 8" in msg and "6 x 7" in msg
    assert "\n" not in msg and "slice1.png" not in msg


def test_missing_slice_number_is_refused_and_named(tmp_path):
    _pngs(tmp_path / "p", {n: (4, 4) for n in (1, 2, 4, 5)})
    with pytest.raises(ValueError, match=r"slice number 3 is missing .*slice1\.png \.\. slice5"):
        open_volume(tmp_path / "p", voxel_size=0.1)
    with pytest.raises(ValueError, match="slice number 3 is missing"):
        open_volume(str(tmp_path / "p" / "slice*.png"), voxel_size=0.1)


def test_dicom_slices_with_other_orientation_are_named(tmp_path):
    _tiny_series(tmp_path / "o", [0.0, 1.0, 2.0, 3.0], iop={2: [0, 1, 0, 0, 0, -1]})
    with pytest.raises(ValueError, match=r"differ in orientation .*im002\.dcm is") as err:
        open_volume(tmp_path / "o")
    assert "im000" not in str(err.value)


def test_dicom_slices_of_another_size_or_pixel_spacing_are_named(tmp_path):
    _tiny_series(tmp_path / "s", [0.0, 1.0, 2.0])
    ds = pydicom.dcmread(tmp_path / "s" / "im001.dcm")
    small = ds.pixel_array[:4, :4].copy()
    ds.Rows = ds.Columns = 4
    ds.PixelData = small.tobytes()
    ds.save_as(tmp_path / "s" / "im001.dcm")
    with pytest.raises(ValueError, match=r"differ in size: most are 8 x 8 .*im001\.dcm is 4 x 4"):
        open_volume(tmp_path / "s")
    _tiny_series(tmp_path / "p", [0.0, 1.0, 2.0])
    ds = pydicom.dcmread(tmp_path / "p" / "im002.dcm")
    ds.PixelSpacing = [0.5, 0.5]
    ds.save_as(tmp_path / "p" / "im002.dcm")
    with pytest.raises(ValueError, match=r"differ in PixelSpacing: .*im002\.dcm is 0\.5 x 0\.5"):
        open_volume(tmp_path / "p")


def test_dicom_slices_with_uneven_spacing_are_named(tmp_path):
    _tiny_series(tmp_path / "g", [0.0, 2.5, 7.5, 10.0])
    with pytest.raises(ValueError, match=r"im001\.dcm to im002\.dcm: 5 mm"):
        open_volume(tmp_path / "g")


def _truncate(path, keep=0.7):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize("kind", ["imagej", "plain", "lzw"])
def test_truncated_tiff(tmp_path, kind):
    data = np.arange(6 * 20 * 20, dtype=np.uint16).reshape(6, 20, 20)
    path = tmp_path / "t.tif"
    options = {"imagej": {"imagej": True}, "plain": {}, "lzw": {"compression": "lzw"}}[kind]
    tifffile.imwrite(path, data, **options)
    _truncate(path)
    with pytest.raises(ValueError, match=r"t\.tif: the (TIFF|file) is truncated"):
        open_volume(path, voxel_size=0.1)


def test_truncated_nrrd_and_npy(tmp_path):
    import nrrd

    data = np.arange(4 * 5 * 6, dtype=np.uint16).reshape(4, 5, 6)
    header = {"spacings": [1, 1, 1], "encoding": "raw"}
    nrrd.write(str(tmp_path / "v.nrrd"), data, header, index_order="C")
    _truncate(tmp_path / "v.nrrd")
    with pytest.raises(ValueError, match=r"v\.nrrd: the file is truncated"):
        open_volume(tmp_path / "v.nrrd")
    nrrd.write(
        str(tmp_path / "z.nrrd"),
        data,
        {"spacings": [1, 1, 1], "encoding": "gzip"},
        index_order="C",
    )
    _truncate(tmp_path / "z.nrrd", 0.9)
    lazy = open_volume(tmp_path / "z.nrrd")  # compressed: found when the data is read
    with pytest.raises(ValueError, match=r"z\.nrrd: the compressed NRRD data is truncated"):
        lazy.load()
    np.save(tmp_path / "v.npy", data)
    _truncate(tmp_path / "v.npy")
    with pytest.raises(ValueError, match=r"v\.npy: the file is truncated"):
        open_volume(tmp_path / "v.npy", voxel_size=1.0)


def test_truncated_nifti(tmp_path):
    import nibabel

    xyz = np.random.default_rng(4).integers(-1000, 3000, (16, 16, 16)).astype(np.int16)
    for name in ("t.nii", "t.nii.gz", "h.nii.gz"):
        nibabel.save(nibabel.Nifti1Image(xyz, np.eye(4)), tmp_path / name)
    _truncate(tmp_path / "t.nii")
    _truncate(tmp_path / "t.nii.gz")
    _truncate(tmp_path / "h.nii.gz", 0.01)  # cut inside the header
    with pytest.raises(ValueError, match=r"t\.nii: the file is truncated"):
        open_volume(tmp_path / "t.nii")
    lazy = open_volume(tmp_path / "t.nii.gz")  # compressed: found when the data is read
    with pytest.raises(ValueError, match=r"t\.nii\.gz: the NIfTI data is truncated"):
        lazy.load()
    with pytest.raises(ValueError, match=r"h\.nii\.gz: the file is truncated"):
        open_volume(tmp_path / "h.nii.gz")
