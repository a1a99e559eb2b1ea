"""Porosity -> level calibration of each surface and kind, and the porosity range it can reach.

The level ``c`` of a network solid (solid where ``phi <= c``) or the half-thickness ``t`` of a sheet
(solid where ``|phi| <= t``) that gives porosity ``p`` is a quantile of ``phi`` (or ``|phi|``) over
one unit cell: ``c = Q_phi(1 - p)``. The unit cell is sampled at ``CALIBRATION_SAMPLES^3``
cell-centred points with the same Warp function that generates the part, so calibration and
generation agree; tables are cached per (surface, kind, terms) in the process, and on disk
between runs (:func:`cache_folder`), keyed by the inputs and by the code and library versions
that compute them, so a fresh process does not sample the unit cell again.

The *reachable* porosity range is where the design is a scaffold: the solid is one body (its
largest face-connected piece holds >= 95 % of the solid in a 2x2x2-cell sample) and the pore space
is open (>= 95 % of the void connects to the sample's outside). Both ends are found by bisection.
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scaffold.fields.solid import terms_array
from scaffold.runtime.device import warp

CACHE_ENV = "WARP_SCAFFOLD_CACHE"
"""Environment variable: the folder for cached calibrations, or ``off`` to keep none on disk
(default ``$XDG_CACHE_HOME/warp-scaffold``, else ``~/.cache/warp-scaffold``)."""

CALIBRATION_SAMPLES = 96
CONNECTIVITY_SAMPLES = 40
TABLE_SIZE = 2001


@dataclass(frozen=True)
class Calibration:
    """Level as a function of porosity for one surface and kind.

    Attributes
    ----------
    surface, kind : str
    porosity : (TABLE_SIZE,) float64
        Porosity grid, 0..1.
    level : (TABLE_SIZE,) float64
        Level giving that porosity on the unit cell (decreasing in porosity).
    reachable : (float, float)
        Porosity range where the solid is one body and the pores are open.
    scale : float
        Standard deviation of ``phi`` over the unit cell (to compare two surfaces' fields).
    """

    surface: str
    kind: str
    porosity: np.ndarray
    level: np.ndarray
    reachable: tuple[float, float]
    scale: float = 1.0

    def level_for(self, porosity):
        """Level (network ``c`` or sheet ``t``) for ``porosity`` (scalar or array)."""
        return np.interp(porosity, self.porosity, self.level)

    def porosity_for(self, level):
        """Unit-cell porosity of ``level`` (inverse of :meth:`level_for`)."""
        return np.interp(level, self.level[::-1], self.porosity[::-1])

    def slope(self, porosity: float) -> float:
        """d(level)/d(porosity) at ``porosity`` (finite difference on the table)."""
        dp = 0.01
        lo, hi = max(porosity - dp, 0.0), min(porosity + dp, 1.0)
        return float((self.level_for(hi) - self.level_for(lo)) / (hi - lo))

    def check(self, porosity: float) -> None:
        """Raise ``ValueError`` if ``porosity`` is outside the reachable range."""
        lo, hi = self.reachable
        if not (lo <= hi):
            raise ValueError(
                f"a {self.surface} {self.kind} never forms one solid body with open pores; "
                "choose another surface or kind"
            )
        if not (lo <= porosity <= hi):
            raise ValueError(
                f"porosity {porosity:g} is outside what a {self.surface} {self.kind} reaches "
                f"({lo:.2f}-{hi:.2f})"
            )


def sample_unit_cell(
    surface: str, terms: tuple = (), n: int = CALIBRATION_SAMPLES, fractal=None
) -> np.ndarray:
    """``phi`` at ``n^3`` cell-centred points of one unit cell, shape ``(n, n, n)`` [z, y, x].

    With ``fractal`` (:class:`scaffold.design.grading.Fractal`) the hierarchical function
    ``phi(q) + amplitude * phi(ratio * q)`` is sampled, through the graded kernel.
    """
    wp = warp()
    values = wp.empty((n, n, n), dtype=float, device="cpu")
    h = 1.0 / n
    if fractal is None:
        from kernels.fields import surface_values_kernel

        wp.launch(
            surface_values_kernel(surface),
            dim=values.shape,
            inputs=[
                wp.vec3(h / 2, h / 2, h / 2),
                wp.vec3(h, h, h),
                wp.vec3(1.0, 1.0, 1.0),
                terms_array(terms, "cpu"),
            ],
            outputs=[values],
            device="cpu",
        )
        return values.numpy()
    from kernels.grading import graded_field_kernel

    zero = wp.zeros((1, 1, 1), dtype=float, device="cpu")
    # identity phase map: two nodes per axis at 0 and 1 cell, exact under trilinear sampling
    g = np.stack(np.meshgrid([0.0, 1.0], [0.0, 1.0], [0.0, 1.0], indexing="ij"), -1)
    phase = wp.array(np.ascontiguousarray(g[..., ::-1]), dtype=wp.vec3, device="cpu")
    flat = wp.zeros(2, dtype=float, device="cpu")
    one = wp.vec3(1.0, 1.0, 1.0)
    origin0 = wp.vec3(0.0, 0.0, 0.0)
    wp.launch(
        graded_field_kernel(surface, "network", "unbounded", None, True),
        dim=values.shape,
        inputs=[
            wp.vec3(h / 2, h / 2, h / 2),
            wp.vec3(h, h, h),
            0,
            0,
            zero,
            origin0,
            origin0,
            zero,
            origin0,
            origin0,
            phase,
            origin0,
            one,
            flat,
            flat,
            wp.vec2(1.0, 1.0),
            wp.vec2(0.0, 1.0),
            wp.vec2(float(fractal.ratio), fractal.amplitude),
            terms_array(terms, "cpu"),
            one,
            wp.uint64(0),
            1.0e-6,
            0.0,
        ],
        outputs=[values],
        device="cpu",
    )
    return values.numpy()


def _kind_values(values: np.ndarray, kind: str) -> np.ndarray:
    return np.abs(values) if kind == "sheet" else values


def _connected(solid: np.ndarray) -> tuple[bool, bool]:
    """(solid is one body, void is open to the outside) for a boolean sample."""
    from scipy import ndimage

    from scaffold.fields.islands import border_labels

    def largest_fraction(mask):
        labels, n = ndimage.label(mask)
        if n == 0:
            return 0.0
        sizes = np.bincount(labels.ravel())[1:]
        return sizes.max() / sizes.sum()

    def open_fraction(mask):
        labels, n = ndimage.label(mask)
        if n == 0:
            return 0.0
        touching = border_labels(labels)
        touching = touching[touching > 0]
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
        return sizes[touching].sum() / sizes[1:].sum()

    return largest_fraction(solid) >= 0.95, open_fraction(~solid) >= 0.95


def cache_folder() -> Path | None:
    """Where calibrations are kept between runs (see :data:`CACHE_ENV`); None when off."""
    chosen = os.environ.get(CACHE_ENV, "").strip()
    if chosen.lower() in ("off", "0", "no", "false"):
        return None
    if chosen:
        return Path(chosen).expanduser() / "calibration"
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "warp-scaffold" / "calibration"


@functools.cache
def _code_digest() -> str:
    """Digest of what computes a calibration: this module, the field and surface code, and
    the versions of Warp, NumPy and SciPy."""
    import scipy
    import warp as wp

    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    sources = ("scaffold/fields/calibration.py", "scaffold/fields/solid.py", "kernels/fields.py",
               "kernels/surfaces.py", "scaffold/design/grading.py")  # fmt: skip
    for rel in sources:
        path = root / rel
        h.update(rel.encode() + (path.read_bytes() if path.exists() else b"?"))
    h.update(f"{wp.config.version} {np.__version__} {scipy.__version__}".encode())
    return h.hexdigest()


def _cache_path(surface: str, kind: str, terms: tuple, fractal) -> Path | None:
    folder = cache_folder()
    if folder is None:
        return None
    key = repr((surface, kind, tuple(terms), fractal, CALIBRATION_SAMPLES, CONNECTIVITY_SAMPLES,
                TABLE_SIZE, _code_digest()))  # fmt: skip
    return folder / f"{surface}-{kind}-{hashlib.sha256(key.encode()).hexdigest()[:24]}.npz"


def _load(path: Path | None, surface: str, kind: str) -> Calibration | None:
    """The cached calibration at ``path``; None when absent or unreadable (then recomputed)."""
    if path is None or not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            porosity, level = np.array(z["porosity"]), np.array(z["level"])
            lo, hi = (float(v) for v in z["reachable"])
            scale = float(z["scale"])
    except (OSError, ValueError, KeyError):
        return None
    if porosity.shape != (TABLE_SIZE,) or level.shape != (TABLE_SIZE,):
        return None
    return Calibration(surface, kind, porosity, level, (lo, hi), scale)


def _store(path: Path | None, cal: Calibration) -> None:
    """Write ``cal`` to ``path`` whole (a temporary file, then a rename); a folder that cannot
    be written only costs the next run the sampling."""
    if path is None:
        return
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".cal-", suffix=".npz")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, porosity=cal.porosity, level=cal.level,
                     reachable=np.asarray(cal.reachable, np.float64), scale=cal.scale)  # fmt: skip
        os.replace(tmp, path)
    except OSError:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


@functools.cache
def calibrate(surface: str, kind: str, terms: tuple = (), fractal=None) -> Calibration:
    """Calibration table and reachable range of ``surface``/``kind`` (cached in the process
    and on disk, see :func:`cache_folder`).

    ``fractal`` (:class:`scaffold.design.grading.Fractal`, hashable) calibrates the hierarchical
    form.
    """
    path = _cache_path(surface, kind, terms, fractal)
    cal = _load(path, surface, kind)
    if cal is None:
        cal = _calibrate(surface, kind, terms, fractal)
        _store(path, cal)
    return cal


def _calibrate(surface: str, kind: str, terms: tuple, fractal) -> Calibration:
    """:func:`calibrate` computed: the unit cell sampled, the levels and the reachable range."""
    raw = sample_unit_cell(surface, terms, fractal=fractal)
    values = np.sort(_kind_values(raw, kind).ravel())
    porosity = np.linspace(0.0, 1.0, TABLE_SIZE)
    level = np.quantile(values, 1.0 - porosity).astype(np.float64)

    scale = float(raw.std())
    coarse = _kind_values(
        sample_unit_cell(surface, terms, CONNECTIVITY_SAMPLES, fractal=fractal), kind
    )
    coarse = np.tile(coarse, (2, 2, 2))

    def ok(p):
        return _connected(coarse <= np.interp(p, porosity, level))

    lo, hi = 0.01, 0.99
    if not all(ok(0.5)):
        mid = max((p for p in np.linspace(0.05, 0.95, 19) if all(ok(p))), default=None)
        if mid is None:
            return Calibration(surface, kind, porosity, level, (float("nan"), float("nan")), scale)
    else:
        mid = 0.5
    lo = _bisect(lambda p: ok(p)[1], 0.01, mid, want_high=True)
    hi = _bisect(lambda p: ok(p)[0], mid, 0.99, want_high=False)
    return Calibration(surface, kind, porosity, level, (lo, hi), scale)


def _bisect(pred, a: float, b: float, *, want_high: bool, steps: int = 8) -> float:
    """Edge of the region where ``pred`` holds, to better than 0.01, rounded inwards.

    ``want_high``: ``pred`` holds on ``[edge, b]`` (find the lower edge); else it holds on
    ``[a, edge]`` (find the upper edge).
    """
    if want_high and pred(a):
        return round(a, 2)
    if not want_high and pred(b):
        return round(b, 2)
    for _ in range(steps):
        m = 0.5 * (a + b)
        holds = pred(m)
        if want_high:
            a, b = (a, m) if holds else (m, b)
        else:
            a, b = (m, b) if holds else (a, m)
    if want_high:
        return float(np.ceil(b * 100 - 1e-9) / 100)
    return float(np.floor(a * 100 + 1e-9) / 100)
