"""Every Warp kernel compiles for a CUDA GPU (an H100, sm_90), on a machine without one.

The CUDA paths run only where there is a GPU, and CI has none; Warp's NVRTC (shipped in its
wheel) still turns each module into PTX here, so a kernel that the CPU build accepts but the
CUDA code generator or compiler rejects (a CPU-only construct, a type the device lacks) fails
this test instead of a user's first GPU run. The kernel factories are compiled for the
surfaces, kinds, domains and options the CLI offers.
"""

import importlib
import itertools

import pytest

ARCH = 90  # H100 / H200

MODULES = [
    "fields", "imaging", "distance", "components", "isosurface", "meshes", "domains", "hexmap",
    "mechanics", "voxel_fe",
]  # fmt: skip


def _compile(module):
    import warp as wp

    wp.init()
    try:
        paths = wp.compile_aot_module(module, arch=ARCH, use_ptx=True)
    except RuntimeError as e:
        if "nvrtc" in str(e).lower() and "not" in str(e).lower():
            pytest.skip(f"Warp has no NVRTC here: {e}")
        raise
    assert paths and all(p.exists() and p.stat().st_size > 0 for p in paths)


@pytest.mark.parametrize("name", MODULES)
def test_module_kernels_compile_for_cuda(name):
    _compile(importlib.import_module(f"kernels.{name}"))


def _factory_kernels():
    from kernels import distance, fields, grading, hexmap, imaging
    from kernels.domains import DOMAINS
    from kernels.surfaces import KINDS, SURFACES

    out = []
    for surface in SURFACES:  # the per-node form CUDA runs (rows=False)
        out.append((f"solid_field {surface}", fields.solid_field_kernel(surface, "network", "box")))
    for kind, domain in itertools.product(KINDS, DOMAINS):
        out.append((f"lattice_terms {kind} {domain}",
                    fields.lattice_terms_kernel("gyroid", kind, domain)))  # fmt: skip
    for domain in DOMAINS:
        out.append((f"porosity_counts {domain}", fields.porosity_counts_kernel(domain)))
        out.append((f"region_porosity {domain}", grading.region_porosity_kernel(domain)))
    out.append(("field_from_terms", fields.field_from_terms_kernel()))
    out.append(("surface_values", fields.surface_values_kernel("lidinoid")))
    out.append(("graded", grading.graded_field_kernel("gyroid", "sheet", "cylinder")))
    out.append(("graded blend fractal",
                grading.graded_field_kernel("gyroid", "network", "box", ("schwarz-d", "radial"),
                                            True)))  # fmt: skip
    for axis in (1, 2):
        out.append((f"envelope_pass {axis}", distance.envelope_pass_kernel(axis)))
    for axis in (0, 1, 2):
        out.append((f"box_count {axis}", imaging.box_count_kernel(axis)))
    for axis in (0, 1):
        out.append((f"box_sweep {axis}", imaging.box_sweep_kernel(axis)))
    out.append(("natural_phi", hexmap.natural_phi_kernel("gyroid")))
    out.append(("mapped_field", hexmap.mapped_field_kernel("schwarz-p", "sheet")))
    return out


def test_factory_kernels_compile_for_cuda():
    for _, kernel in _factory_kernels():
        _compile(kernel.module)
