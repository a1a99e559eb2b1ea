"""A domain STL read with NumPy (issue 21): the vertices and faces trimesh reads from the same
file, from files trimesh writes and from bytes laid out by hand; ASCII and binary of one mesh
give one part; bad files refused with one line; no trimesh import on the way."""

import struct
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import trimesh

from scaffold.design.specs import Domain, Grid, Lattice
from scaffold.generation.generate import generate
from scaffold.geometry.mesh import weld_vertices
from scaffold.io.mesh import load_domain, read_stl

MESHES = {
    "cylinder": lambda: trimesh.creation.cylinder(radius=2.5, height=4.0, sections=64),
    "torus": lambda: trimesh.creation.torus(
        major_radius=2.4, minor_radius=1.1, major_sections=24, minor_sections=12
    ),
    "capsule": lambda: trimesh.creation.capsule(height=4.0, radius=2.5, count=[16, 16]),
    "icosphere": lambda: trimesh.creation.icosphere(subdivisions=3, radius=2.0),
}


def _placed(name):
    m = MESHES[name]()
    m.apply_translation([10.0, -3.0, 5.0])  # off the origin: signs and magnitudes mixed
    return m


def _binary_bytes(corners, normals=None, header=b"solid but binary"):
    """A binary STL laid out by hand (80-byte header, uint32 count, 50-byte records), the way
    numpy-stl and most CAD exporters write it; a header starting 'solid' is allowed."""
    corners = np.asarray(corners, np.float32)
    out = [header.ljust(80, b"\0"), struct.pack("<I", len(corners))]
    for i, tri in enumerate(corners):
        n = np.zeros(3, np.float32) if normals is None else normals[i]
        out.append(struct.pack("<12fH", *n, *tri.ravel(), 0))
    return b"".join(out)


def _ascii_exact(corners):
    """ASCII STL whose numbers are the float32 corners exactly (shortest float64 repr)."""
    lines = ["solid exact"]
    for tri in np.asarray(corners, np.float32):
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += ["      vertex " + " ".join(repr(float(x)) for x in v) for v in tri]
        lines += ["    endloop", "  endfacet"]
    return ("\n".join([*lines, "endsolid exact"]) + "\n").encode()


@pytest.mark.parametrize("name", list(MESHES))
@pytest.mark.parametrize("file_type", ["stl", "stl_ascii"])
def test_read_stl_is_what_trimesh_reads(tmp_path, name, file_type):
    """trimesh writes the file and reads it back (merged, processed): the same vertices in the
    same order and the same faces."""
    path = tmp_path / "m.stl"
    _placed(name).export(path, file_type=file_type)
    ref = trimesh.load(path, force="mesh", process=True)
    vertices, faces = read_stl(path)
    np.testing.assert_array_equal(vertices, ref.vertices)
    np.testing.assert_array_equal(faces, ref.faces)


def test_hand_written_binary_stl_with_solid_header(tmp_path):
    """Bytes laid out by hand, the header starting 'solid' (as many exporters write): read as
    binary, every corner where it was written, shared corners one vertex."""
    m = _placed("icosphere")
    corners = m.vertices.astype(np.float32)[m.faces]
    path = tmp_path / "hand.stl"
    path.write_bytes(_binary_bytes(corners))
    vertices, faces = read_stl(path)
    np.testing.assert_array_equal(vertices[faces], corners.astype(np.float64))
    assert len(vertices) == len(m.vertices)  # every corner of the icosphere is shared
    ref = trimesh.load(path, force="mesh", process=True)
    np.testing.assert_array_equal(vertices, ref.vertices)
    np.testing.assert_array_equal(faces, ref.faces)


def test_weld_is_exact():
    """-0.0 and 0.0 are one position; positions one float32 step apart stay two; vertices are
    numbered by first appearance."""
    one = np.float32(1.0)
    step = np.nextafter(one, np.float32(2.0))
    corners = np.array(
        [
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -0.0]],
            [[0.0, 0.0, 0.0], [step, 0.0, 0.0], [1.0, 0.0, 0.0]],
        ],
        np.float32,
    )
    vertices, faces = weld_vertices(corners)
    np.testing.assert_array_equal(faces, [[0, 1, 2], [2, 3, 0]])
    assert len(vertices) == 4 and vertices[3, 0] == step
    assert not np.signbit(vertices).any()


def test_ascii_and_binary_of_one_mesh_give_one_part(tmp_path):
    """The same float32 corners as binary and as (exact) ASCII STL: the same domain and
    bitwise the same generated mesh, level and porosity; and the same as the domain made from
    trimesh's reading of the file."""
    m = _placed("torus")
    corners = m.vertices.astype(np.float32)[m.faces]
    (tmp_path / "b.stl").write_bytes(_binary_bytes(corners))
    (tmp_path / "a.stl").write_bytes(_ascii_exact(corners))
    binary, text = load_domain(tmp_path / "b.stl"), load_domain(tmp_path / "a.stl")
    ref = trimesh.load(tmp_path / "b.stl", force="mesh", process=True)
    theirs = Domain.from_mesh(ref.vertices, ref.faces, name="b.stl")
    for d in (text, theirs):
        np.testing.assert_array_equal(d.vertices, binary.vertices)
        np.testing.assert_array_equal(d.faces, binary.faces)
        assert d.origin == binary.origin and d.size == binary.size
    lattice = Lattice(surface="gyroid", porosity=0.7, cell_size=1.5)
    grid = Grid.covering(binary, voxel=0.12)
    runs = [generate(lattice, d, grid) for d in (binary, text)]
    np.testing.assert_array_equal(runs[0].mesh.vertices, runs[1].mesh.vertices)
    np.testing.assert_array_equal(runs[0].mesh.faces, runs[1].mesh.faces)
    assert runs[0].report["level"] == runs[1].report["level"]
    assert runs[0].report["watertight"] and runs[0].report["bodies"] == 1


def _refusal(path):
    with pytest.raises(ValueError) as info:
        load_domain(path)
    message = str(info.value)
    assert "\n" not in message and repr(path.name) in message
    return message


def test_bad_binary_files_refused_in_one_line(tmp_path):
    m = _placed("cylinder")
    corners = m.vertices.astype(np.float32)[m.faces]
    good = _binary_bytes(corners)
    not_stl = "is not an STL file (neither binary: 84 bytes + 50 per triangle"
    cases = {
        "truncated.stl": good[:-20],
        "missing_record.stl": good[:-50],
        "count.stl": good[:80] + struct.pack("<I", len(corners) + 7) + good[84:],
        "short.stl": good[:50],
        "empty.stl": b"",
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        assert not_stl in _refusal(tmp_path / name), name
    (tmp_path / "zero.stl").write_bytes(good[:80] + struct.pack("<I", 0))
    assert "holds no triangles" in _refusal(tmp_path / "zero.stl")
    for bad in (np.nan, np.inf):
        c = corners.copy()
        c[3, 1, 2] = bad
        (tmp_path / "nan.stl").write_bytes(_binary_bytes(c))
        assert "non-finite vertex coordinates (1 of" in _refusal(tmp_path / "nan.stl")


def test_bad_ascii_files_refused_in_one_line(tmp_path):
    m = _placed("cylinder")
    text = _ascii_exact(m.vertices.astype(np.float32)[m.faces])
    (tmp_path / "half.stl").write_bytes(text[: len(text) // 2])
    assert "ends before 'endsolid'" in _refusal(tmp_path / "half.stl")
    (tmp_path / "word.stl").write_bytes(text.replace(b"vertex ", b"vertex abc ", 1))
    assert "could not be read" in _refusal(tmp_path / "word.stl")
    (tmp_path / "nan.stl").write_bytes(text.replace(b"vertex ", b"vertex nan ", 1))
    assert "could not be read" in _refusal(tmp_path / "nan.stl")  # four numbers on a line
    first = text.split(b"vertex ")[1].split()[0]
    (tmp_path / "nan3.stl").write_bytes(text.replace(first, b"nan", 1))
    assert "non-finite vertex coordinates" in _refusal(tmp_path / "nan3.stl")
    (tmp_path / "none.stl").write_bytes(b"solid x\nendsolid x\n")
    assert "holds no triangles" in _refusal(tmp_path / "none.stl")
    (tmp_path / "notes.stl").write_bytes(b"these are my notes\n")
    assert "is not an STL file" in _refusal(tmp_path / "notes.stl")


def test_open_and_crossing_stl_refused_as_before(tmp_path):
    """An open box, one face flipped, two overlapping spheres: refused by the checks, with
    their messages."""
    box = trimesh.creation.box((4, 4, 4))
    trimesh.Trimesh(box.vertices, box.faces[:-1]).export(tmp_path / "open.stl")
    assert "is not closed (open edges or inconsistent winding)" in _refusal(tmp_path / "open.stl")
    flipped = box.faces.copy()
    flipped[0] = flipped[0][::-1]
    trimesh.Trimesh(box.vertices, flipped, process=False).export(tmp_path / "flip.stl")
    assert "is not closed" in _refusal(tmp_path / "flip.stl")
    a = trimesh.creation.icosphere(2, radius=2.0)
    b = a.copy()
    b.apply_translation([1.5, 0, 0])
    trimesh.util.concatenate([a, b]).export(tmp_path / "overlap.stl")
    assert "intersects itself (" in _refusal(tmp_path / "overlap.stl")


def test_stl_domain_loads_without_trimesh(tmp_path):
    """Loading an STL domain imports neither trimesh nor SciPy's sparse graphs."""
    path = tmp_path / "c.stl"
    _placed("cylinder").export(path)
    code = textwrap.dedent(
        f"""
        import sys
        from scaffold.io.mesh import load_domain
        d = load_domain({str(path)!r})
        assert len(d.faces) == 256, len(d.faces)
        print(sorted(m for m in ("trimesh", "scipy.sparse") if m in sys.modules))
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
