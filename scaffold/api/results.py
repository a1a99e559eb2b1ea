"""What the public API returns: values with their report, a ``save`` by extension, and a short
HTML view for notebooks (``_repr_html_``: a table and a small figure).

* :class:`Scaffold` -- :func:`scaffold.generate`: the closed mesh and its report;
* :class:`Analysis` -- :func:`scaffold.analyze`: the scan's measures and maps;
* :class:`PrintProgram` -- :func:`scaffold.toolpath`: G-code, the JSON plan, the design;
* :class:`Stiffness` -- :func:`scaffold.mechanics`: the apparent modulus and the stress field.

Results are frozen; computing them is the API's job, writing a file is ``save``'s.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

PathLike = str | os.PathLike


def _suffix(path: PathLike) -> str:
    return Path(path).suffix.lower()


@dataclass(frozen=True, kw_only=True, eq=False)
class Scaffold:
    """A generated scaffold (:func:`scaffold.generate`).

    Attributes
    ----------
    mesh : Mesh
        Closed triangle mesh: ``vertices`` (V, 3) float32 [mm], ``faces`` (F, 3) int.
    report : dict
        Achieved values: ``porosity_target``, ``porosity_voxel``, ``porosity_mesh``,
        ``watertight``, ``triangles``, ``porosity_regions``, ``timings_s``, ... (JSON-ready).
    lattice : Lattice
    domain : Domain
    grid : Grid
        The design it was made from.
    """

    mesh: object
    report: dict = field(repr=False)
    lattice: object = field(repr=False)
    domain: object = field(repr=False)
    grid: object = field(repr=False)

    def __repr__(self) -> str:
        r = self.report
        return (
            f"Scaffold({r['surface']} {r['kind']}, porosity {r['porosity_voxel']:.3f}, "
            f"{r['triangles']:,} triangles, watertight={r['watertight']})"
        )

    def save(self, path: PathLike, *, ascii_stl: bool = False) -> Path:
        """Write the mesh (``.stl .ply .obj .3mf .glb``) or the report (``.json``).

        Parameters
        ----------
        path : path-like
            The extension picks the format (binary STL unless ``ascii_stl``).

        Returns
        -------
        Path

        Raises
        ------
        ValueError
            An unknown extension (the valid ones listed), or a mesh that is not watertight.
        """
        if _suffix(path) == ".json":
            from scaffold.io.files import write_json

            return write_json(path, self.report)
        from scaffold.io.mesh import export_mesh, exporter_for

        exporter_for(path, ascii_stl=ascii_stl)
        if not self.report["watertight"]:
            raise ValueError("the mesh is not watertight; nothing was written (try a finer voxel)")
        return export_mesh(self.mesh, path, ascii_stl=ascii_stl)

    def to_trimesh(self):
        """The mesh as a :class:`trimesh.Trimesh` (mm)."""
        return self.mesh.to_trimesh()

    def section(self, z: float):
        """The solid region cut by the plane at height ``z`` [mm].

        Returns
        -------
        shapely.Polygon or MultiPolygon
            ``(x, y)`` in mm, holes as interiors; empty where the plane misses the part.
        """
        from scaffold.io.html_report import mesh_sections

        return mesh_sections(self.mesh, [float(z)])[0]

    def _rows(self) -> list[tuple[str, object]]:
        r = self.report
        return [
            ("surface", f"{r['surface']} {r['kind']}"),
            (
                "domain [mm]",
                f"{r['domain']['shape']} " + " x ".join(f"{s:g}" for s in r["domain"]["size_mm"]),
            ),
            ("voxel [mm]", r["voxel_mm"]),
            ("porosity target", r["porosity_target"]),
            ("porosity voxel", r["porosity_voxel"]),
            ("porosity mesh", r["porosity_mesh"]),
            ("worst region error", r["porosity_region_max_error"]),
            ("triangles", f"{r['triangles']:,}"),
            ("watertight", r["watertight"]),
            ("device", r["device"]),
        ]

    def _repr_html_(self) -> str:
        from scaffold.io.notebook import card, svg_polygons

        z0, z1 = (
            float(v) for v in (self.mesh.vertices[:, 2].min(), self.mesh.vertices[:, 2].max())
        )
        z = 0.5 * (z0 + z1)
        section = self.section(z)
        box = float(np.prod(self.domain.size[:2]))
        fig = svg_polygons(
            section, f"section z = {z:.2f} mm: solid {section.area / box:.2f} of the box"
        )
        return card("Scaffold", self._rows(), fig)


@dataclass(frozen=True, kw_only=True, eq=False)
class Analysis:
    """A scan's analysis (:func:`scaffold.analyze`): ``a['bv_tv']``, maps, porosity maps.

    Attributes
    ----------
    result : scaffold.imaging.analysis.Analysis
        Everything measured: the report, the shown slice's masks and thickness maps, the
        profiles' fits.
    options : AnalysisOptions
        How it was measured.
    roi : LazyVolume or None
        The region of interest (after cropping).
    max_memory_gb : float [GB] or None
    """

    result: object
    options: object = field(repr=False)
    roi: object = field(default=None, repr=False)
    max_memory_gb: float | None = field(default=None, repr=False)
    _maps: dict = field(default_factory=dict, repr=False)

    def __repr__(self) -> str:
        r = self.report
        shape = " x ".join(str(n) for n in r["input"]["shape_zyx"])
        return f"Analysis({r['input']['source']}: {shape} voxels, BV/TV {r['bv_tv']:.4f})"

    @property
    def report(self) -> dict:
        """The JSON-ready report (lengths in mm; NaN as None)."""
        return self.result.report

    def __getitem__(self, key: str):
        return self.result.report[key]

    def __contains__(self, key: str) -> bool:
        return key in self.result.report

    def keys(self):
        """The report's keys (``bv_tv``, ``porosity``, ``tb_th_mm``, ``glcm``, ...)."""
        return self.result.report.keys()

    @property
    def volume(self):
        """The analysed (cropped) volume, as opened (:class:`LazyVolume`)."""
        return self.result.volume

    @property
    def voxel_size_mm(self) -> tuple[float, float, float]:
        """``(z, y, x)`` [mm]."""
        return self.result.volume.voxel_size_mm

    @property
    def maps(self) -> dict:
        """The shown slice's 2-D maps ``[y, x]``: ``grey``, ``bone`` (bool), ``roi`` (bool),
        ``quantized`` (levels), ``thickness_mm`` and ``spacing_mm`` (local thickness of bone and
        pores, None without ``thickness``); and ``porosity``, the 3-D porosity map computed with
        the measures (None without ``window``)."""
        r = self.result
        return {
            "grey": r.slice_grey,
            "bone": r.slice_mask,
            "roi": r.slice_roi,
            "quantized": r.quantized,
            "thickness_mm": r.slice_thickness_mm,
            "spacing_mm": r.slice_spacing_mm,
            "porosity": r.porosity_map,
        }

    def porosity_map(self, window: float | tuple[float, float, float], *, stride: int = 1):
        """The moving-window porosity map of the segmentation (what a graded scaffold follows).

        Segmented with the analysis's own threshold, ROI and smoothing; brick by brick for a big
        scan. Computed once per window and kept.

        Parameters
        ----------
        window : float or (3,) float [mm]
            Window edge (one value or ``z y x``), on the scan.
        stride : int
            Keep every N-th voxel along each axis.

        Returns
        -------
        PorosityMap
            ``porosity`` ``[z, y, x]`` void fractions (NaN outside the ROI), ``voxel_size_mm``.
        """
        import dataclasses

        from scaffold.imaging.analysis import analyze
        from scaffold.imaging.volume import voxel_triple

        win = voxel_triple(window, name="window")
        key = (win, int(stride))
        if key in self._maps:
            return self._maps[key]
        own = self.options.window_mm
        if own is not None and voxel_triple(own) == win and self.options.map_stride == stride:
            pmap = self.result.porosity_map
        else:
            opt = dataclasses.replace(
                self.options,
                threshold=float(self.report["segmentation"]["threshold"]),
                window_mm=win,
                map_stride=int(stride),
                thickness=False,
                slice_index=self.result.slice_index,
            )
            budget = None if self.max_memory_gb is None else self.max_memory_gb * 1e9
            pmap = analyze(self.volume, opt, roi=self.roi, max_memory=budget).porosity_map
        self._maps[key] = pmap
        return pmap

    def save(self, path: PathLike) -> Path:
        """Write the report (``.json``)."""
        from scaffold.io.files import write_json

        if _suffix(path) != ".json":
            raise ValueError(f"an analysis is saved as its .json report, got {Path(path).name!r}")
        return write_json(path, self.report)

    def save_figures(self, folder: PathLike) -> list[Path]:
        """Write the PNG figures of ``scaffold analyze --figures`` into ``folder``."""
        from scaffold.io.figures import write_figures

        return [Path(p) for p in write_figures(self.result, folder)]

    def _rows(self) -> list[tuple[str, object]]:
        r = self.report
        vox = " x ".join(f"{v * 1000:.4g}" for v in r["input"]["voxel_size_mm"])
        rows = [
            ("source", Path(str(r["input"]["source"])).name),
            ("voxels (z y x)", " x ".join(str(n) for n in r["input"]["shape_zyx"])),
            ("voxel [um]", vox),
            ("threshold", f"{r['segmentation']['method']} {r['segmentation']['threshold']:.5g}"),
            ("BV/TV", r["bv_tv"]),
            ("porosity", r["porosity"]),
        ]
        for key, label, scale in (
            ("tb_th_mm", "Tb.Th [um]", 1000),
            ("tb_sp_mm", "Tb.Sp [um]", 1000),
            ("tb_n_per_mm", "Tb.N [1/mm]", 1),
            ("bs_bv_per_mm", "BS/BV [1/mm]", 1),
            ("conn_d_per_mm3", "Conn.D [1/mm^3]", 1),
            ("da", "DA", 1),
        ):
            if r.get(key) is not None:
                rows.append((label, r[key] * scale))
        return rows

    def _repr_html_(self) -> str:
        from scaffold.io.notebook import card, png_img

        res = self.result
        grey = res.slice_grey.astype(np.float64)
        lo, hi = float(grey.min()), float(grey.max())
        g = ((grey - lo) / (hi - lo if hi > lo else 1.0) * 255).astype(np.uint8)
        rgb = np.stack([g, g, g], axis=-1)
        rgb[res.slice_mask] = (0.45 * rgb[res.slice_mask] + [140, 60, 0]).astype(np.uint8)
        fig = png_img(rgb[::-1], f"slice {res.slice_index}: bone in orange")
        return card("Analysis", self._rows(), fig)


@dataclass(frozen=True, kw_only=True, eq=False)
class PrintProgram:
    """A planned print (:func:`scaffold.toolpath`).

    Attributes
    ----------
    gcode : str
        The program, as written to a ``.gcode`` file.
    plan : dict
        The hierarchical JSON toolpath (layers -> paths -> points; what :meth:`verify` checks).
    report : dict
        Layers, paths, spacings, porosity errors, material, time, bounds (JSON-ready).
    toolpath : Toolpath
    design : SliceDesign
        The design and its comparison maps.
    profile : PrinterProfile
    origin_mm : (2,) float [mm]
        ``(y, x)`` of pixel ``[0, 0]``'s centre on the bed.
    pixel_mm : (2,) float [mm]
        ``(y, x)`` pixel at print scale.
    """

    gcode: str = field(repr=False)
    report: dict = field(repr=False)
    toolpath: object = field(repr=False)
    design: object = field(repr=False)
    profile: object = field(repr=False)
    origin_mm: tuple[float, float] = (0.0, 0.0)
    pixel_mm: tuple[float, float] = (1.0, 1.0)
    _plan_meta: dict = field(default_factory=dict, repr=False)  # the JSON plan's ``meta``

    @cached_property
    def plan(self) -> dict:
        """The hierarchical JSON toolpath, built from :attr:`toolpath` when first asked for
        (then kept): a print that is only written as G-code never spends the time on it."""
        from scaffold.io.toolpath import toolpath_document

        return toolpath_document(self.toolpath, meta=self._plan_meta)

    def __repr__(self) -> str:
        r = self.report
        return (
            f"PrintProgram({r['layers']} layers, {r['paths']} paths on {r['printer']}, "
            f"{len(self.gcode.splitlines()):,} lines)"
        )

    def verify(self, *, porosity_tolerance: float = 0.05) -> dict:
        """Re-simulate the G-code against the profile and the plan (``scaffold verify``).

        Returns
        -------
        dict
            ``ok``, ``errors`` (``{kind, line, message}``), ``bounds_mm``, ``regions``
            (achieved vs target porosity), ``min_strand_gap_mm``, ``checks``, ...
        """
        from scaffold.printer.verify import verify_gcode

        return verify_gcode(
            self.gcode, self.profile, plan=self.plan, porosity_tolerance=porosity_tolerance
        )

    def save(self, path: PathLike) -> Path:
        """Write the G-code (``.gcode .gco .nc .g``) or the JSON plan (``.json``)."""
        from scaffold.printer.gcode import GCODE_SUFFIXES

        suffix = _suffix(path)
        if suffix == ".json":
            from scaffold.io.files import write_json

            return write_json(path, self.plan)
        if suffix in GCODE_SUFFIXES:
            from scaffold.io.toolpath import write_gcode

            return write_gcode(path, self.gcode)
        raise ValueError(
            f"cannot write {Path(path).name!r}: a program is saved as G-code "
            f"({' '.join(GCODE_SUFFIXES)}) or as its .json plan"
        )

    def save_previews(self, folder: PathLike) -> list[Path]:
        """PNG previews (each layer, the porosity maps, the designs compared) into ``folder``
        (created if missing)."""
        from scaffold.io.toolpath import write_previews

        folder = Path(folder)
        folder.mkdir(exist_ok=True)
        d = self.design
        ny, nx = d.design_maps.shape[1:]
        (oy, ox), (py, px) = self.origin_mm, self.pixel_mm
        extent = (ox - 0.5 * px, ox + (nx - 0.5) * px, oy - 0.5 * py, oy + (ny - 0.5) * py)
        return write_previews(
            folder,
            self.toolpath,
            design_map=d.design_maps[0],
            image_map=d.image_maps[0],
            extent=extent,
            comparison={
                f"{m} ({err:.1f} %)": d.comparison_maps[m]
                for m, err in (
                    ("fit", d.porosity_error_fit),
                    ("paper", d.porosity_error_paper),
                    ("uniform", d.porosity_error_uniform),
                )
            },
        )

    def _rows(self) -> list[tuple[str, object]]:
        r = self.report
        return [
            ("printer", r["printer"]),
            ("nozzle [mm]", r["nozzle_mm"]),
            ("layers", r["layers"]),
            ("paths", r["paths"]),
            ("porosity design (mean)", r["porosity_design"]["mean"]),
            ("porosity image (mean)", r["porosity_image_mean"]),
            ("error vs image [%]", r["porosity_error_proposed"]),
            ("material [mm^3]", r["material_volume_mm3"]),
            ("time [min]", r["estimated_time_s"] / 60),
            ("G-code lines", f"{len(self.gcode.splitlines()):,}"),
        ]

    def _repr_html_(self) -> str:
        from scaffold.io.notebook import card, svg_polylines

        colours = ("#0b3d91", "#c0392b")
        lines = [
            (path.points, colours[layer.index % 2])
            for layer in self.toolpath.layers[:2]
            for path in layer.paths
        ]
        return card(
            "PrintProgram", self._rows(), svg_polylines(lines, "layers 0 (blue) and 1 (red)")
        )


@dataclass(frozen=True, kw_only=True, eq=False)
class Stiffness:
    """A compression test's answer (:func:`scaffold.mechanics`).

    Attributes
    ----------
    result : Compression
        The solve: modulus, reaction, von Mises per voxel, displacements.
    model : VoxelModel
        The voxels analysed.
    material : Material
    report : dict
        JSON-ready (what ``scaffold mechanics --report`` writes).
    """

    result: object = field(repr=False)
    model: object = field(repr=False)
    material: object = field(repr=False)
    report: dict = field(repr=False)

    def __repr__(self) -> str:
        return (
            f"Stiffness(E = {self.youngs_modulus_mpa:,.1f} MPa along {self.result.axis}, "
            f"relative density {self.relative_density:.3f}, {self.material.name})"
        )

    @property
    def youngs_modulus_mpa(self) -> float:
        """Apparent Young's modulus along the load axis [MPa]."""
        return float(self.result.youngs_modulus_mpa)

    @property
    def relative_density(self) -> float:
        """Solid volume over envelope volume (1 - porosity)."""
        return float(self.result.relative_density)

    @property
    def reaction_force_n(self) -> float:
        """Platen reaction [N]."""
        return float(self.result.reaction_force_n)

    def von_mises_mpa(self) -> np.ndarray:
        """Von Mises stress per voxel, (nz, ny, nx) float32 [MPa], NaN in void voxels."""
        return self.result.von_mises_volume()

    def save(self, path: PathLike) -> Path:
        """Write the report (``.json``), the stress field (``.vtu``) or stress slices (``.png``)."""
        suffix = _suffix(path)
        if suffix == ".json":
            from scaffold.io.files import write_json

            return write_json(path, self.report)
        if suffix == ".vtu":
            from scaffold.io.vtu import write_stress_vtu

            return Path(write_stress_vtu(path, self.result))
        if suffix == ".png":
            from scaffold.io.stress_figures import plot_stress_slices

            return Path(plot_stress_slices(path, self.result, voxel=self.model.voxel))
        raise ValueError(
            f"cannot write {Path(path).name!r}: a stiffness is saved as .json, .vtu or .png"
        )

    def _rows(self) -> list[tuple[str, object]]:
        r = self.report
        return [
            ("E [MPa]", r["youngs_modulus_mpa"]),
            ("relative density", r["relative_density"]),
            ("reaction [N]", r["reaction_force_n"]),
            ("von Mises p95 [MPa]", r["von_mises_p95_mpa"]),
            ("von Mises max [MPa]", r["von_mises_max_mpa"]),
            ("load", f"{r['load']} {100 * r['strain']:g}% along {r['axis']}"),
            ("material", r["material"]["name"]),
            ("voxels", " x ".join(str(n) for n in r["model"]["shape_zyx"])),
            ("solver", f"{r['solver']['name']}, {r['solver']['iterations']} iterations"),
        ]

    def _repr_html_(self) -> str:
        from scaffold.io.notebook import card, colour_map, png_img

        vm = self.von_mises_mpa()
        axis = {"x": 2, "y": 1, "z": 0}[self.result.axis]
        # a section along the load: x-z for a z load (rows = the load axis, drawn upwards)
        mid = vm[:, vm.shape[1] // 2, :] if axis == 0 else vm[vm.shape[0] // 2]
        fig = png_img(colour_map(mid, lo=0.0), "von Mises [MPa], mid section")
        return card("Stiffness", self._rows(), fig)


@dataclass(frozen=True, kw_only=True, eq=False)
class Report:
    """A one-page HTML report of results (:func:`scaffold.report`).

    Attributes
    ----------
    html : str
        The page: a table per result and interactive 3-D views of the scaffold and the toolpath
        layers, self-contained (no network).
    """

    html: str = field(repr=False)

    def __repr__(self) -> str:
        return f"Report({len(self.html):,} characters of HTML)"

    def save(self, path: PathLike) -> Path:
        """Write the page (``.html``)."""
        if _suffix(path) not in (".html", ".htm"):
            raise ValueError(f"a report is saved as .html, got {Path(path).name!r}")
        from scaffold.io.html_report import write_html

        return write_html(path, self.html)

    def _repr_html_(self) -> str:
        import html

        return (
            f'<iframe srcdoc="{html.escape(self.html)}" style="width:100%;height:600px;'
            'border:1px solid #e1e5ee"></iframe>'
        )
