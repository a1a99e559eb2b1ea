"""Mesh files: export by file extension (``EXPORTERS``), every file written whole or not at
all; a domain mesh read by extension (``DOMAIN_READERS``: STL with NumPy, the rest by trimesh).

Coordinates are millimetres. Binary STL, ASCII STL, PLY (binary) and OBJ are written with NumPy,
never per-triangle Python. 3MF is the core specification's package (one model part, its
relationships and content types), ``unit="millimeter"``, written the same way every time: the
production extension's ``p:UUID`` values are derived from the mesh, and the zip entries carry a
fixed time, so the same design gives the same file byte for byte.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import uuid
import zipfile
from pathlib import Path

import numpy as np

from scaffold.geometry.mesh import Mesh
from scaffold.io.files import OutputSet, atomic_write

STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])


def _unit_normals(tri: np.ndarray) -> np.ndarray:
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def stl_records(mesh: Mesh, *, out: np.ndarray | None = None) -> np.ndarray:
    """Binary-STL records (normal, three corners, attribute) of ``mesh``: Warp CPU passes over
    ranges of the faces (one per core) fill the 12 floats of every record in place (about 6x
    NumPy's gathers and cross products). ``out``: (F,) ``STL_RECORD`` records to fill (their
    attributes left as they are, 0 in a buffer made with ``np.zeros``) instead of new ones."""
    rec = np.zeros(len(mesh.faces), dtype=STL_RECORD) if out is None else out
    if len(rec) != len(mesh.faces):
        raise ValueError(f"{len(rec)} records for {len(mesh.faces)} faces")
    if len(mesh.faces) == 0:
        return rec
    if len(mesh.vertices) >= 2**31:
        tri = mesh.vertices[mesh.faces]
        rec["normal"] = _unit_normals(tri)
        rec["corners"] = tri
        return rec
    from kernels.meshes import stl_rows
    from scaffold.geometry.mesh import host_warp_arrays
    from scaffold.runtime.device import split_launch, warp

    wp = warp()
    points, faces = host_warp_arrays(mesh.vertices, mesh.faces)
    # the records' 12 floats as an unaligned (F, 12) view the kernel writes into
    rows = wp.array(
        ptr=rec.ctypes.data, shape=(len(rec), 12), strides=(STL_RECORD.itemsize, 4), dtype=float,
        device="cpu",
    )  # fmt: skip

    def part(lo: int, hi: int) -> None:
        wp.launch(
            stl_rows, dim=hi - lo, inputs=[points, faces[lo:hi]], outputs=[rows[lo:hi]],
            device="cpu",
        )  # fmt: skip

    split_launch(part, len(rec), stl_rows, "cpu", most=max(1, len(rec) // 65536))
    return rec


def stl_header(text: str = "warp-scaffold binary STL, units mm") -> bytes:
    """80-byte binary STL header."""
    return text.encode("ascii")[:80].ljust(80, b" ")


@contextlib.contextmanager
def _opened(path, outputs: OutputSet | None):
    if outputs is None:
        with atomic_write(path, "wb") as fh:
            yield fh
    else:
        with outputs.open(path, "wb") as fh:
            yield fh


class _SyncBehind:
    """Send what is written to ``fh`` to the disk as it comes: after each :meth:`wrote`, an
    ``fdatasync`` in a thread beside the writer once the previous one is done, so the writer
    never waits for the disk and the final sync of a big file waits for its last pieces only.
    ``fh`` without a file descriptor (an in-memory buffer) is not synced."""

    def __init__(self, fh, pool):
        self.fh, self.pool, self.pending = fh, pool, None
        try:
            self.fd = fh.fileno()
        except (AttributeError, OSError, ValueError):
            self.fd = None

    def wrote(self) -> None:
        if self.fd is None:
            return
        if self.pending is None or self.pending.done():
            if self.pending is not None:
                self.pending.result()  # raises what the last sync met
            self.fh.flush()
            self.pending = self.pool.submit(os.fdatasync, self.fd)

    def finish(self) -> None:
        if self.pending is not None:
            self.pending.result()


def _write_records(mesh: Mesh, fh, buffer: list, sync: _SyncBehind) -> None:
    """``mesh``'s binary-STL records in parts of 2^20 faces: one block of records (kept in
    ``buffer``, filled again for each part, so no new pages) written as bytes, not copied."""
    step = 1 << 20
    if buffer and len(buffer[0]) < min(step, len(mesh.faces)):
        buffer.clear()  # a bigger part than the block made for an earlier one
    for start in range(0, len(mesh.faces), step):
        part = Mesh(mesh.vertices, mesh.faces[start : start + step])
        if not buffer:
            buffer.append(np.zeros(min(step, len(mesh.faces)), dtype=STL_RECORD))
        rec = stl_records(part, out=buffer[0][: len(part.faces)])
        fh.write(memoryview(rec).cast("B"))
        sync.wrote()


@contextlib.contextmanager
def stl_stream(path: str | os.PathLike, *, outputs: OutputSet | None = None):
    """Write a binary STL piece by piece; yields ``add(mesh)``. The triangle count in the header
    is patched at the end; the file appears only when the block finishes (atomic), or with the
    rest of ``outputs`` (:func:`scaffold.io.files.output_set`) when given. What is written goes
    to the disk as it comes (:class:`_SyncBehind`), so the final sync of a file of gigabytes
    waits for its last pieces only."""
    from concurrent.futures import ThreadPoolExecutor

    with _opened(path, outputs) as fh, ThreadPoolExecutor(1) as flusher:
        fh.write(stl_header())
        fh.write(np.uint32(0).tobytes())
        total = [0]
        buffer = [np.zeros(1 << 20, dtype=STL_RECORD)]  # pages touched only as parts use them
        sync = _SyncBehind(fh, flusher)

        def add(mesh: Mesh) -> None:
            _write_records(mesh, fh, buffer, sync)
            total[0] += len(mesh.faces)

        yield add
        sync.finish()
        if total[0] >= 2**32:
            raise ValueError(f"{total[0]:,} triangles do not fit a binary STL (at most 2^32 - 1)")
        fh.seek(80)
        fh.write(np.uint32(total[0]).tobytes())
        fh.seek(0, os.SEEK_END)


def write_stl(mesh: Mesh, fh) -> None:
    """Binary STL, sent to the disk as it is written (:class:`_SyncBehind`)."""
    from concurrent.futures import ThreadPoolExecutor

    fh.write(stl_header())
    fh.write(np.uint32(len(mesh.faces)).tobytes())
    with ThreadPoolExecutor(1) as flusher:
        sync = _SyncBehind(fh, flusher)
        _write_records(mesh, fh, [], sync)
        sync.finish()


def write_stl_ascii(mesh: Mesh, fh) -> None:
    """ASCII STL (large files: prefer binary)."""
    tri = mesh.vertices[mesh.faces].astype(np.float64)
    rows = np.concatenate([_unit_normals(tri)[:, None, :], tri], axis=1).reshape(-1, 12)
    fmt = (
        "facet normal %.6e %.6e %.6e\n outer loop\n"
        "  vertex %.6e %.6e %.6e\n  vertex %.6e %.6e %.6e\n  vertex %.6e %.6e %.6e\n"
        " endloop\nendfacet\n"
    )
    fh.write(b"solid warp-scaffold\n")
    for start in range(0, len(rows), 100_000):
        block = rows[start : start + 100_000]
        fh.write(("".join(fmt % tuple(r) for r in block)).encode("ascii"))
    fh.write(b"endsolid warp-scaffold\n")


def write_ply(mesh: Mesh, fh) -> None:
    """Binary little-endian PLY with float32 vertices and int32 faces."""
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment warp-scaffold, units mm\n"
        f"element vertex {len(mesh.vertices)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        f"element face {len(mesh.faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    fh.write(header.encode("ascii"))
    fh.write(np.ascontiguousarray(mesh.vertices, dtype="<f4").tobytes())
    face = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"] = 3
    face["v"] = mesh.faces
    fh.write(face.tobytes())


def write_obj(mesh: Mesh, fh) -> None:
    """Wavefront OBJ (1-based indices)."""
    import io

    buf = io.StringIO()
    buf.write("# warp-scaffold, units mm\n")
    np.savetxt(buf, mesh.vertices, fmt="v %.6f %.6f %.6f")
    np.savetxt(buf, mesh.faces + 1, fmt="f %d %d %d")
    fh.write(buf.getvalue().encode("ascii"))


_3MF_CORE = "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"
_3MF_PRODUCTION = "http://schemas.microsoft.com/3dmanufacturing/production/2015/06"
_3MF_CONTENT_TYPES = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<Types xmlns="http://schemas.openxmlformats.org/package/2006/content-types">'
    '<Default Extension="rels" '
    'ContentType="application/vnd.openxmlformats-package.relationships+xml"/>'
    '<Default Extension="model" '
    'ContentType="application/vnd.ms-package.3dmanufacturing-3dmodel+xml"/>'
    "</Types>\n"
)
_3MF_RELS = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<Relationships xmlns="http://schemas.openxmlformats.org/package/2006/relationships">'
    '<Relationship Target="/3D/3dmodel.model" Id="rel0" '
    'Type="http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"/>'
    "</Relationships>\n"
)
ZIP_TIME = (1980, 1, 1, 0, 0, 0)
"""Time stamp of every 3MF zip entry (the earliest a zip holds): files differ only by content."""


def _uuid(digest: bytes, what: str) -> str:
    """A version-4-shaped UUID derived from ``digest`` and a role name (deterministic)."""
    return str(uuid.UUID(bytes=hashlib.sha256(digest + what.encode()).digest()[:16], version=4))


def _xml_rows(fmt: str, values: np.ndarray) -> bytes:
    """One XML element per row of ``values``: one C-level ``%`` per block of rows."""
    parts = []
    step = 1 << 16
    for start in range(0, len(values), step):
        block = values[start : start + step]
        parts.append((fmt * len(block)) % tuple(block.ravel().tolist()))
    return "".join(parts).encode("ascii")


def write_3mf(mesh: Mesh, fh) -> None:
    """3MF (core specification, unit millimetre): one object, one build item."""
    verts = np.ascontiguousarray(mesh.vertices, dtype="<f4")
    faces = np.ascontiguousarray(mesh.faces, dtype="<i8")
    digest = hashlib.sha256(verts.tobytes() + faces.tobytes()).digest()
    model = b"".join(
        [
            b'<?xml version="1.0" encoding="UTF-8"?>\n',
            f'<model unit="millimeter" xml:lang="en-US" xmlns="{_3MF_CORE}" '
            f'xmlns:p="{_3MF_PRODUCTION}">'.encode(),
            b'<metadata name="Application">warp-scaffold</metadata>',
            f'<resources><object id="1" type="model" p:UUID="{_uuid(digest, "object")}">'.encode(),
            b"<mesh><vertices>",
            _xml_rows('<vertex x="%.9g" y="%.9g" z="%.9g"/>', verts.astype(np.float64)),
            b"</vertices><triangles>",
            _xml_rows('<triangle v1="%d" v2="%d" v3="%d"/>', faces),
            b"</triangles></mesh></object></resources>",
            f'<build p:UUID="{_uuid(digest, "build")}">'.encode(),
            f'<item objectid="1" p:UUID="{_uuid(digest, "item")}"/>'.encode(),
            b"</build></model>\n",
        ]
    )
    with zipfile.ZipFile(fh, "w") as z:
        for name, data in (
            ("[Content_Types].xml", _3MF_CONTENT_TYPES.encode()),
            ("_rels/.rels", _3MF_RELS.encode()),
            ("3D/3dmodel.model", model),
        ):
            info = zipfile.ZipInfo(name, date_time=ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, data)


GLB_SCALE = 0.001
"""glTF lengths are metres: the mesh is stored in mm under a node scaled by this."""


def glb_bytes(mesh: Mesh, *, name: str = "scaffold") -> bytes:
    """A binary glTF 2.0 (``.glb``) holding ``mesh``: one triangle primitive, no material.

    The vertices are stored as they are (float32 mm, exact) under a node that scales them by
    :data:`GLB_SCALE`, since glTF's unit is the metre; ``asset.extras.units`` says so. Indices are
    uint32 (uint16 for fewer than 65,536 vertices is not used: one layout for every size).
    """
    import json

    verts = np.ascontiguousarray(mesh.vertices, dtype="<f4")
    faces = np.ascontiguousarray(mesh.faces, dtype="<u4")
    if len(verts) >= 2**32 - 1:
        raise ValueError(f"{len(verts):,} vertices do not fit a glTF uint32 index")
    index_bytes = faces.tobytes()
    pad = (-len(index_bytes)) % 4
    binary = index_bytes + b"\0" * pad + verts.tobytes()
    lo = verts.min(axis=0) if len(verts) else np.zeros(3, np.float32)
    hi = verts.max(axis=0) if len(verts) else np.zeros(3, np.float32)
    doc = {
        "asset": {"version": "2.0", "generator": "warp-scaffold", "extras": {"units": "mm"}},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": name, "mesh": 0, "scale": [GLB_SCALE] * 3}],
        "meshes": [{"name": name, "primitives": [{"attributes": {"POSITION": 1}, "indices": 0}]}],
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": len(index_bytes), "target": 34963},
            {
                "buffer": 0,
                "byteOffset": len(index_bytes) + pad,
                "byteLength": verts.nbytes,
                "target": 34962,
            },
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5125, "count": int(faces.size), "type": "SCALAR"},
            {
                "bufferView": 1,
                "componentType": 5126,
                "count": len(verts),
                "type": "VEC3",
                "min": [float(v) for v in lo],
                "max": [float(v) for v in hi],
            },
        ],
    }
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * ((-len(text)) % 4)
    binary += b"\0" * ((-len(binary)) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join(
        [
            np.array([0x46546C67, 2, total], "<u4").tobytes(),  # 'glTF', version 2, length
            np.array([len(text), 0x4E4F534A], "<u4").tobytes(),  # JSON chunk
            text,
            np.array([len(binary), 0x004E4942], "<u4").tobytes(),  # BIN chunk
            binary,
        ]
    )


def write_glb(mesh: Mesh, fh) -> None:
    """Binary glTF 2.0 (:func:`glb_bytes`)."""
    fh.write(glb_bytes(mesh))


EXPORTERS = {
    ".stl": write_stl,
    ".stla": write_stl_ascii,
    ".ply": write_ply,
    ".obj": write_obj,
    ".3mf": write_3mf,
    ".glb": write_glb,
}
"""File extension -> writer ``(mesh, binary file) -> None``. ``.stla`` is ASCII STL."""


def exporter_for(path: str | os.PathLike, *, ascii_stl: bool = False):
    """Writer for ``path``'s extension; ``ValueError`` naming the valid ones if unknown."""
    ext = Path(path).suffix.lower()
    if ext == ".stl" and ascii_stl:
        ext = ".stla"
    if ext not in EXPORTERS or ext == ".stla" and Path(path).suffix.lower() != ".stl":
        valid = ", ".join(e for e in EXPORTERS if e != ".stla")
        raise ValueError(
            f"cannot write {Path(path).name!r}: unknown mesh extension; valid: {valid}"
        )
    return EXPORTERS[ext]


def export_mesh(
    mesh: Mesh,
    path: str | os.PathLike,
    *,
    ascii_stl: bool = False,
    outputs: OutputSet | None = None,
) -> Path:
    """Write ``mesh`` to ``path`` in the format its extension names, atomically.

    Parameters
    ----------
    mesh : Mesh
    path : path-like
        ``.stl`` (binary, or ASCII with ``ascii_stl``), ``.ply``, ``.obj``, ``.3mf`` or ``.glb``
        (binary glTF, for viewers and the web).
    outputs : OutputSet, optional
        Write as part of this set (:func:`scaffold.io.files.output_set`): the file appears with
        the others, when the set commits.
    """
    writer = exporter_for(path, ascii_stl=ascii_stl)
    with _opened(path, outputs) as fh:
        writer(mesh, fh)
    return Path(path)


def _not_stl(name: str) -> ValueError:
    return ValueError(
        f"domain mesh {name!r} is not an STL file (neither binary: 84 bytes + 50 per "
        "triangle, nor ASCII: 'solid' ... 'facet')"
    )


def _no_triangles(name: str) -> ValueError:
    return ValueError(f"domain mesh {name!r} holds no triangles")


_ASCII_VERTEX = re.compile(rb"\bvertex[ \t]+([^\r\n]*)", re.IGNORECASE)
"""The text after each ASCII STL ``vertex`` keyword, to the end of its line."""


def read_stl(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of a binary or ASCII STL file, corners at the same position welded.

    Binary when the file is ``84 + 50 * count`` bytes (the count at bytes 80-84, as trimesh
    decides; a binary header may itself start with ``solid``), else ASCII when it starts with
    ``solid`` (the three numbers after each ``vertex``; several solids are joined). Read with
    NumPy alone (no trimesh import); the vertices and faces equal trimesh's
    ``load(path, process=True)`` (tested) except that positions are welded exactly where trimesh
    rounds to 1e-8 mm (the same for any binary STL whose coordinates are all 0 or at least
    0.125 mm in size: float32 steps there exceed 1e-8).

    Parameters
    ----------
    path : path-like
        An ``.stl`` file.

    Returns
    -------
    vertices : (V, 3) float64 [mm]
        The file's float32 (binary) or decimal (ASCII) coordinates.
    faces : (F, 3) int64
        In the file's order, corners as written (the file's normals are not used).

    Raises
    ------
    ValueError
        One line naming the file: not laid out as either form (a truncated binary file, a
        triangle count that does not match the size), no triangles, unreadable numbers,
        non-finite coordinates.
    """
    from scaffold.geometry.mesh import weld_vertices

    p = Path(path)
    data = p.read_bytes()
    count = int(np.frombuffer(data, "<u4", 1, 80)[0]) if len(data) >= 84 else -1
    if len(data) == 84 + STL_RECORD.itemsize * count:
        corners = np.frombuffer(data, STL_RECORD, count, 84)["corners"]
    elif data.lstrip()[:5].lower() == b"solid" and b"\0" not in data[:84]:
        found = _ASCII_VERTEX.findall(data)
        lower = data.lower()
        if not found and b"facet" not in lower and b"endsolid" not in lower:
            raise _not_stl(p.name)
        if found and b"endsolid" not in lower[lower.rfind(b"vertex") :]:
            raise ValueError(
                f"domain mesh {p.name!r} could not be read: the ASCII STL ends before "
                "'endsolid' (truncated?)"
            )
        if len(found) % 3:
            raise ValueError(
                f"domain mesh {p.name!r} could not be read: {len(found)} ASCII STL vertices, "
                "not three per facet"
            )
        numbers = b" ".join(found).split()
        if len(numbers) != 3 * len(found):
            raise ValueError(
                f"domain mesh {p.name!r} could not be read: {len(numbers)} numbers on "
                f"{len(found)} ASCII STL vertex lines, not three on each"
            )
        try:
            corners = np.array(numbers).astype(np.float64).reshape(-1, 3, 3)
        except ValueError as exc:
            raise ValueError(f"domain mesh {p.name!r} could not be read: {exc}") from None
    else:
        raise _not_stl(p.name)
    if not len(corners):
        raise _no_triangles(p.name)
    if not np.isfinite(corners).all():
        bad = int((~np.isfinite(corners)).any(axis=(1, 2)).sum())
        raise ValueError(
            f"domain mesh {p.name!r} has non-finite vertex coordinates ({bad} of "
            f"{len(corners)} triangles)"
        )
    vertices, faces = weld_vertices(corners)
    return vertices.astype(np.float64), faces


def _read_with_trimesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of an OBJ, PLY, OFF or 3MF file, by trimesh (merged, processed)."""
    import trimesh

    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise ValueError(f"domain mesh {path.name!r} could not be read: {exc}") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        if path.stat().st_size > 0:
            raise ValueError(
                f"domain mesh {path.name!r}: no triangles could be read from it as "
                f"{path.suffix.lower()}; is it a mesh file?"
            )
        raise _no_triangles(path.name)
    return np.asarray(loaded.vertices), np.asarray(loaded.faces)


DOMAIN_READERS = {
    ".stl": read_stl,
    ".obj": _read_with_trimesh,
    ".ply": _read_with_trimesh,
    ".off": _read_with_trimesh,
    ".3mf": _read_with_trimesh,
}
"""Domain mesh extension -> reader ``path -> (vertices (V, 3) [mm], faces (F, 3))``; STL by
NumPy (:func:`read_stl`), the rest by trimesh."""

DOMAIN_MESH_EXTENSIONS = tuple(DOMAIN_READERS)


def load_domain(path: str | os.PathLike, *, shell: float = 0.0):
    """A closed triangle mesh file (mm, positioned as in the file) as a :class:`Domain`.

    Vertices shared by position are merged (STL stores none). Raises ``ValueError`` for an
    unreadable, empty, open or self-intersecting mesh, naming the file.
    """
    from scaffold.design.specs import Domain

    p = Path(path)
    reader = DOMAIN_READERS.get(p.suffix.lower())
    if reader is None:
        raise ValueError(
            f"domain mesh {p.name!r}: unknown extension; valid: {', '.join(DOMAIN_MESH_EXTENSIONS)}"
        )
    if not p.is_file():
        raise ValueError(f"domain mesh {p} does not exist")
    vertices, faces = reader(p)
    return Domain.from_mesh(vertices, faces, shell=shell, name=p.name)
