"""warp-scaffold: porous bone-tissue-engineering scaffolds from CT images to STL and G-code.

The Python API (the command line is a thin layer over it)::

    import scaffold

    s = scaffold.generate(surface="gyroid", kind="network", porosity=0.7, cell_size=2.5,
                          box=(10, 10, 10), grid=96, device="cpu")
    s.save("part.stl")
    a = scaffold.analyze(scaffold.load_volume("scan.tif"))    # a["bv_tv"], a.porosity_map(0.2)
    p = scaffold.toolpath("scan.tif", nozzle=0.25, layers=2, scale=40)   # p.gcode, p.save()
    k = scaffold.mechanics(s, voxel=0.3125)                   # k.youngs_modulus_mpa
    scaffold.stream(p, "virtual")                             # or "/dev/ttyUSB0"
    scaffold.report(s, a, p, k).save("report.html")           # with 3-D views

Importing :mod:`scaffold` is cheap: the names above are imported on first use, and Warp,
scikit-image and trimesh by the modules that use them. Conventions, stated once and obeyed
everywhere:

* lengths in millimetres, angles in degrees, feed rates in mm/min;
* volumes (fields, CT images, porosity maps) are NumPy/Warp arrays indexed ``[z, y, x]``;
* a *solid function* is ``<= 0`` in solid material and ``> 0`` in void (pore) space;
* porosity is the void fraction (0 = fully dense, 1 = empty).
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING

__version__ = "0.1.0"

_EXPORTS = {
    "generate": "scaffold.api.functions",
    "analyze": "scaffold.api.functions",
    "toolpath": "scaffold.api.functions",
    "mechanics": "scaffold.api.functions",
    "stream": "scaffold.api.functions",
    "load_volume": "scaffold.api.functions",
    "report": "scaffold.api.functions",
    "Scaffold": "scaffold.api.results",
    "Analysis": "scaffold.api.results",
    "PrintProgram": "scaffold.api.results",
    "Stiffness": "scaffold.api.results",
    "Report": "scaffold.api.results",
}
"""Public name -> the module it is imported from on first use."""

__all__ = [
    "__version__",
    "generate",
    "analyze",
    "toolpath",
    "mechanics",
    "stream",
    "load_volume",
    "report",
    "Scaffold",
    "Analysis",
    "PrintProgram",
    "Stiffness",
    "Report",
]

if TYPE_CHECKING:
    from scaffold.api.functions import (
        analyze,
        generate,
        load_volume,
        mechanics,
        report,
        stream,
        toolpath,
    )
    from scaffold.api.results import Analysis, PrintProgram, Report, Scaffold, Stiffness


def _api_function(name: str):
    """The API function ``name``, imported from its module of :data:`_EXPORTS` on first use."""
    return getattr(importlib.import_module(_EXPORTS[name]), name)


class _CallableModule(types.ModuleType):
    """A module that is also the API function of its name.

    ``scaffold.mechanics`` is both a function of the API and a module (``scaffold/mechanics/``):
    importing the module sets the package's attribute to it, so the module itself must be the
    function. Calling it calls :func:`scaffold.api.functions.mechanics`; its attributes stay the
    module's (``scaffold.mechanics.elasticity`` is still the module).
    """

    def __call__(self, *args, **kwargs):
        return _api_function(self._api_name)(*args, **kwargs)

    @property
    def __signature__(self):
        import inspect

        return inspect.signature(_api_function(self._api_name))


def _callable_module(name: str) -> None:
    """Make the module ``scaffold.<name>`` callable as ``scaffold.api.<name>`` (see above)."""
    module = sys.modules[f"scaffold.{name}"]
    module._api_name = name
    module.__class__ = _CallableModule


_MODULES = ("mechanics",)
"""API names that are also modules of the package (see :class:`_CallableModule`)."""


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'scaffold' has no attribute {name!r}")
    if name in _MODULES:
        value = importlib.import_module(f"scaffold.{name}")  # callable: see _CallableModule
    else:
        value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
