"""Filament spacing from porosity for bi-layer zigzag scaffolds (Ahsan, Xie & Khoda).

A bi-layer unit cell is two layers of cylindrical strands of diameter ``D``, the strands of one
layer at an angle ``theta`` to those of the other; the cell is ``2 D`` high (layer thickness =
strand diameter). The paper's eq. (3) gives the spacing ``L`` (centre to centre) for a porosity
``p``::

    L = pi D (1 + 1/sin(theta)) / (8 (1 - p))                                    (3)

and eq. (4) the porosity of a cell whose two layers have different spacings (``theta = 90``)::

    p = 1 - pi D (Lx + Ly) / (8 Lx Ly)                                            (4)

:func:`cell_porosity` uses the form that reduces to both, ``p = 1 - pi D (1 + 1/sin theta)
(La + Lb) / (16 La Lb)``. Strands touch when ``L = D``; closer, they overlap, so the smallest
porosity a design reaches is ``1 - pi (1 + 1/sin theta) / 8`` (``1 - pi/4`` at 90 degrees).

Algorithm 2 (:func:`variational_spacing`) walks across a layer: the predicted grey value ``P^``
at the current position (from the fitted Bezier curves of the image profiles) is turned into a
porosity by a :class:`GreyToPorosity` mapping, eq. (3) gives the next spacing, the position
moves on by it, and so on until the far edge.

Eq. (4) is additive in the two layers' strand densities, ``1 - p = k (1/La + 1/Lb)``
(:func:`solid_factor`), so the gaps that best follow a porosity map solve a bounded weighted-L1
problem in one density per position along each walk (:func:`fit_separable_density`);
:func:`strands_from_density` turns a density back into strand positions.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

OVERLAP_POLICIES = ("raise", "clamp")
"""What to do with a porosity below the reachable minimum: refuse, or clamp with a warning."""


def _check_diameter(diameter: float) -> float:
    d = float(diameter)
    if not (math.isfinite(d) and d > 0):
        raise ValueError(f"strand diameter must be a positive number of mm, got {diameter!r}")
    return d


def _check_theta(theta: float) -> float:
    t = float(theta)
    if not (math.isfinite(t) and 0.0 < t < 180.0):
        raise ValueError(
            f"bi-layer angle theta must be between 0 and 180 degrees (exclusive), got {theta!r}"
        )
    return t


def _cell_factor(theta: float) -> float:
    """``1 + 1/sin(theta)``, the angle factor of eq. (3)."""
    return 1.0 + 1.0 / math.sin(math.radians(_check_theta(theta)))


def min_porosity(*, theta: float = 90.0) -> float:
    """The smallest porosity reachable without overlapping strands (``L = D``).

    Parameters
    ----------
    theta : float [deg]
        Angle between the strands of the two layers of a bi-layer cell.

    Returns
    -------
    float
        ``max(0, 1 - pi (1 + 1/sin theta) / 8)``; ``1 - pi/4 = 0.2146`` at 90 degrees. At small
        angles the strands cover the cell at any spacing >= D and the bound is 0.
    """
    return max(0.0, 1.0 - math.pi * _cell_factor(theta) / 8.0)


def check_porosity(porosity, *, theta: float = 90.0, on_overlap: str = "raise"):
    """Porosities a design can reach: refuse or clamp those that would make strands overlap.

    Parameters
    ----------
    porosity : float or array_like
        Target void fractions.
    theta : float [deg]
    on_overlap : {'raise', 'clamp'}
        Below :func:`min_porosity`: raise ``ValueError``, or clamp to it with a warning that says
        how many values were clamped.

    Returns
    -------
    float or ndarray float64
        The porosities, clamped where asked.
    """
    if on_overlap not in OVERLAP_POLICIES:
        raise ValueError(
            f"unknown overlap policy {on_overlap!r}; valid: {', '.join(OVERLAP_POLICIES)}"
        )
    p = np.asarray(porosity, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        raise ValueError("porosity must be finite (got NaN or infinity)")
    if np.any(p >= 1.0):
        raise ValueError(
            f"porosity {float(p.max()):g} is not a void fraction below 1 (no material at all)"
        )
    lo = min_porosity(theta=theta)
    low = p < lo - 1e-12
    if np.any(low):
        worst = float(p.min())
        msg = (
            f"porosity {worst:.4f} is below {lo:.4f}, the least a bi-layer at {theta:g} degrees "
            f"reaches before strands overlap (spacing = diameter)"
        )
        if on_overlap == "raise":
            raise ValueError(msg)
        warnings.warn(
            f"{msg}; clamped {int(low.sum())} of {p.size} value(s) to {lo:.4f}", stacklevel=2
        )
        p = np.maximum(p, lo)
    return float(p) if p.ndim == 0 else p


def spacing_from_porosity(porosity, *, diameter: float, theta: float = 90.0):
    """Eq. (3): centre-to-centre strand spacing for a porosity.

    Parameters
    ----------
    porosity : float or array_like
        Void fraction(s), each at least :func:`min_porosity` and below 1 (see
        :func:`check_porosity` to clamp first).
    diameter : float [mm]
        Strand diameter ``D``.
    theta : float [deg]
        Bi-layer angle.

    Returns
    -------
    float or ndarray float64 [mm]
        ``L = pi D (1 + 1/sin theta) / (8 (1 - p))``, always ``>= D``.

    Raises
    ------
    ValueError
        A porosity that needs ``L < D`` (overlapping strands), or one not below 1.
    """
    d = _check_diameter(diameter)
    if isinstance(porosity, float) and min_porosity(theta=theta) - 1e-12 <= porosity < 1.0:
        # one value in range (Algorithm 2 asks once per strand): the same arithmetic in floats
        spacing = math.pi * d * _cell_factor(theta) / (8.0 * (1.0 - float(porosity)))
        return spacing if spacing >= d else d
    p = np.asarray(check_porosity(porosity, theta=theta, on_overlap="raise"), dtype=np.float64)
    spacing = math.pi * d * _cell_factor(theta) / (8.0 * (1.0 - p))
    spacing = np.maximum(spacing, d)  # rounding at exactly the minimum
    return float(spacing) if spacing.ndim == 0 else spacing


def cell_porosity(spacing_a, spacing_b, *, diameter: float, theta: float = 90.0):
    """Eq. (4): porosity of a bi-layer cell whose layers have spacings ``La`` and ``Lb``.

    Parameters
    ----------
    spacing_a, spacing_b : float or array_like [mm]
        Spacings of the two layers (``Lx``, ``Ly`` at 90 degrees); each at least ``diameter``.
    diameter : float [mm]
    theta : float [deg]

    Returns
    -------
    float or ndarray float64
        ``1 - pi D (1 + 1/sin theta) (La + Lb) / (16 La Lb)``: eq. (4) at 90 degrees, eq. (3)
        solved for ``p`` when ``La = Lb``.
    """
    d = _check_diameter(diameter)
    la = np.asarray(spacing_a, dtype=np.float64)
    lb = np.asarray(spacing_b, dtype=np.float64)
    if np.any(~np.isfinite(la)) or np.any(~np.isfinite(lb)):
        raise ValueError("spacings must be finite")
    if np.any(la < d * (1 - 1e-9)) or np.any(lb < d * (1 - 1e-9)):
        raise ValueError(
            f"a spacing below the strand diameter {d:g} mm means overlapping strands "
            f"(smallest given: {float(min(la.min(), lb.min())):g} mm)"
        )
    p = 1.0 - math.pi * d * _cell_factor(theta) * (la + lb) / (16.0 * la * lb)
    return float(p) if p.ndim == 0 else p


@dataclass(frozen=True, kw_only=True)
class GreyToPorosity:
    """Linear mapping from a predicted quantised grey value ``P^`` to a porosity.

    Quantised images take levels ``0 .. levels-1``; level 0 is pore (dark) and maps to
    ``porosity_max``, level ``levels-1`` is bone (bright) and maps to ``porosity_min``, values in
    between linearly; values outside ``[0, levels-1]`` (a Bezier curve may overshoot) are clipped
    first::

        p = porosity_max - (porosity_max - porosity_min) * clip(P^, 0, levels-1) / (levels-1)

    Attributes
    ----------
    levels : int
        Quantisation levels ``l`` (at least 2).
    porosity_min : float
        Porosity given to bone (level ``l-1``).
    porosity_max : float
        Porosity given to pore (level 0).
    """

    levels: int = 8
    porosity_min: float = 0.3
    porosity_max: float = 0.9

    def __post_init__(self):
        if int(self.levels) != self.levels or self.levels < 2:
            raise ValueError(f"levels must be an integer >= 2, got {self.levels!r}")
        lo, hi = float(self.porosity_min), float(self.porosity_max)
        if not (math.isfinite(lo) and lo <= hi < 1.0):
            raise ValueError(
                f"porosity range must satisfy min <= max < 1, got min {lo:g}, max {hi:g}"
            )

    def __call__(self, grey):
        """Porosity for grey value(s) ``grey`` (float or array, levels units), in [0, 0.999]."""
        g = np.clip(np.asarray(grey, dtype=np.float64), 0.0, self.levels - 1)
        p = self.porosity_max - (self.porosity_max - self.porosity_min) * g / (self.levels - 1)
        p = np.clip(p, 0.0, 0.999)
        return float(p) if p.ndim == 0 else p

    def scalar(self, grey: float) -> float:
        """``self(grey)`` for one Python float, in floats (the same operations and value)."""
        top = self.levels - 1
        g = grey
        if not 0.0 < g < top:
            g = float(np.clip(np.float64(g), 0.0, top))
        p = self.porosity_max - (self.porosity_max - self.porosity_min) * g / top
        if not 0.0 < p < 0.999:
            p = float(np.clip(np.float64(p), 0.0, 0.999))
        return p


def variational_spacing(
    porosity_at: Callable[[float], float],
    *,
    start: float,
    stop: float,
    diameter: float,
    theta: float = 90.0,
    on_overlap: str = "clamp",
    max_strands: int = 100_000,
) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 2: strand positions across a layer, each spacing from the porosity where it starts.

    Starting at ``x0 = start``, the spacing ``l_k = L(p(x_k))`` (eq. 3) is computed from the
    porosity at the current position and the next strand is placed at ``x_{k+1} = x_k + l_k``,
    until ``x`` passes ``stop``. (The paper writes ``l = pi r / (2 (1 - p))`` with ``r = D/2``:
    the same formula at 90 degrees.)

    Parameters
    ----------
    porosity_at : callable
        ``x [mm] -> porosity`` along the walk, e.g. ``GreyToPorosity`` of a fitted Bezier
        prediction.
    start, stop : float [mm]
        Where the walk starts (the first strand) and the far edge.
    diameter : float [mm]
    theta : float [deg]
    on_overlap : {'raise', 'clamp'}
        For porosities below the reachable minimum (see :func:`check_porosity`).
    max_strands : int
        Safety bound on the number of strands.

    Returns
    -------
    positions : (K,) float64 [mm]
        Strand positions ``x_0 < x_1 < ... <= stop``.
    spacings : (K,) float64 [mm]
        ``l_k``, the spacing computed at each strand (``x_{k+1} - x_k`` for all but the last).
    """
    d = _check_diameter(diameter)
    if on_overlap not in OVERLAP_POLICIES:
        raise ValueError(
            f"unknown overlap policy {on_overlap!r}; valid: {', '.join(OVERLAP_POLICIES)}"
        )
    start, stop = float(start), float(stop)
    if not (math.isfinite(start) and math.isfinite(stop)) or stop < start:
        raise ValueError(f"walk must go from start to a stop at or after it, got {start}..{stop}")
    positions, spacings = [], []
    x = start
    clamped = 0
    lo = min_porosity(theta=theta)
    while x <= stop + 1e-9:
        if len(positions) >= max_strands:
            raise ValueError(
                f"more than {max_strands} strands across {stop - start:g} mm: the diameter "
                f"{d:g} mm is too small for this part"
            )
        p = float(porosity_at(x))
        if p < lo - 1e-12:
            if on_overlap == "raise":
                check_porosity(p, theta=theta, on_overlap="raise")
            clamped += 1
            p = lo
        l = spacing_from_porosity(p, diameter=d, theta=theta)
        positions.append(x)
        spacings.append(l)
        x += l
    if clamped:
        warnings.warn(
            f"{clamped} strand spacing(s) asked for a porosity below {lo:.4f}, the least a "
            f"bi-layer at {theta:g} degrees reaches before strands overlap; clamped to it "
            f"(spacing = diameter {d:g} mm)",
            stacklevel=2,
        )
    return np.asarray(positions, dtype=np.float64), np.asarray(spacings, dtype=np.float64)


def solid_factor(*, diameter: float, theta: float = 90.0) -> float:
    """``k = pi D (1 + 1/sin theta) / 16`` [mm]: eq. (4) is ``1 - p = k (1/La + 1/Lb)``.

    A bi-layer's solid fraction is additive in its two layers' strand densities ``1/L``, so the
    solid fraction a pair of layers gives a point is the sum of one function of the position
    along each walk direction: what :func:`fit_separable_density` fits.
    """
    return math.pi * _check_diameter(diameter) * _cell_factor(theta) / 16.0


def _interleaved(index: np.ndarray, n: int) -> np.ndarray:
    """An order of the samples in which each bin's samples keep their order and the bins take
    turns: the first sample of every bin (by bin), then the second of every bin, and so on."""
    by_bin = np.argsort(index, kind="stable")
    first = np.concatenate([[0], np.cumsum(np.bincount(index, minlength=n))[:-1]])
    rank = np.empty_like(by_bin)
    rank[by_bin] = np.arange(index.size) - first[index[by_bin]]
    return np.lexsort((index, rank))


def fit_separable_density(
    solid,
    weight,
    index_a,
    index_b,
    *,
    size: tuple[int, int],
    factor: float,
    density_range: tuple[float, float],
    start: tuple[np.ndarray, np.ndarray] | None = None,
    fixed_b: bool = False,
    iterations: int = 30,
    inner: int = 3,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Strand densities of two layers whose eq.-(4) solid fraction best matches a target.

    The model at sample ``m`` is ``factor * (u[index_a[m]] + v[index_b[m]])`` (``u``, ``v`` the
    strand densities ``1/L`` [1/mm] of the two layers in bins along their walk directions); the
    objective is the weighted absolute error ``sum_m weight[m] |model[m] - solid[m]|``, with
    each density in ``density_range``. With ``weight = 1/p_image`` this is the sum of the
    relative porosity errors ``|p_design - p_image| / p_image`` (the solid fractions differ by
    the same amount as the porosities).

    It is iteratively reweighted least squares (IRLS): each outer step replaces ``|r|`` by
    ``r^2 / max(|r|, eps)`` and minimises that quadratic by ``inner`` sweeps of exact block
    updates (with ``v`` fixed each ``u_i`` is a weighted mean over its bin, clipped to the
    bounds: the exact minimiser of a one-dimensional convex quadratic on an interval; then
    likewise ``v``), with ``eps`` halved each step. The problem is convex; the best iterate by
    the true objective is returned.

    Parameters
    ----------
    solid : (M,) float
        Target solid fraction ``1 - p`` per sample.
    weight : (M,) float
        Non-negative weight per sample.
    index_a, index_b : (M,) int
        Bin of each sample along each layer's walk direction (``0 .. size - 1``).
    size : (2,) int
        Number of bins of each layer.
    factor : float [mm]
        :func:`solid_factor`.
    density_range : (2,) float [1/mm]
        ``(1 / largest gap, 1 / D)``.
    start : (u, v), optional
        Initial densities (default the constant that best fits the mean solid fraction).
    fixed_b : bool
        Keep ``v`` at ``start[1]`` (fit one layer against a fixed partner).
    iterations, inner : int
        Outer (reweighting) steps and block sweeps per step.

    Returns
    -------
    u : (size[0],) float64 [1/mm]
    v : (size[1],) float64 [1/mm]
    objective : float
        ``sum weight |model - solid|`` at the returned densities.
    """
    s = np.asarray(solid, dtype=np.float64).ravel()
    w = np.asarray(weight, dtype=np.float64).ravel()
    ia = np.asarray(index_a, dtype=np.intp).ravel()
    ib = np.asarray(index_b, dtype=np.intp).ravel()
    na, nb = (int(v) for v in size)
    lo, hi = (float(v) for v in density_range)
    if not (s.shape == w.shape == ia.shape == ib.shape):
        raise ValueError(
            f"solid {s.shape}, weight {w.shape} and bin indices {ia.shape}, {ib.shape} must be "
            "one value per sample"
        )
    if not (0 < lo <= hi and math.isfinite(hi)):
        raise ValueError(f"density range must satisfy 0 < low <= high, got {density_range}")
    if s.size == 0:
        raise ValueError("no samples to fit the strand densities to")
    if ia.min() < 0 or ia.max() >= na or ib.min() < 0 or ib.max() >= nb:
        raise ValueError(f"bin indices must lie in 0..{na - 1} and 0..{nb - 1}")
    k = float(factor)
    if start is None:
        c = float(np.clip(np.average(s, weights=w + 1e-300) / (2 * k), lo, hi))
        u, v = np.full(na, c), np.full(nb, c)
    else:
        u = np.clip(np.asarray(start[0], dtype=np.float64), lo, hi).copy()
        v = np.clip(np.asarray(start[1], dtype=np.float64), lo, hi).copy()
        if u.shape != (na,) or v.shape != (nb,):
            raise ValueError(f"start densities must have shapes ({na},), ({nb},)")
    target = s / k

    # the samples' densities u[ia] and v[ib] are gathered once per update and reused (the same
    # arithmetic on the same floats as gathering them afresh each time); every per-sample
    # step writes into arrays kept for the whole fit (the same operations, no temporaries).
    # Gathers take mode="clip": the indices were checked above, and "raise" buffers its output.
    ua, vb = np.take(u, ia, mode="clip"), np.take(v, ib, mode="clip")
    total = ua + vb
    buf, c = np.empty_like(s), np.empty_like(s)
    # v's bin sums in a second order of the samples (``in_b``): each bin's samples keep their
    # order, so every sum adds the same floats in the same order (bincount adds in sample
    # order, one bin at a time), but consecutive samples fall in different bins; in raster
    # order a row-wise walk's samples fill one bin after another, and each addition waits for
    # the one before it
    in_b = _interleaved(ib, nb)
    ia_b, ib_b, target_b = ia[in_b], ib[in_b], target[in_b]
    ua_b, c_b, buf_b = np.empty_like(s), np.empty_like(s), np.empty_like(s)

    def objective(total):
        np.multiply(k, total, out=buf)
        np.subtract(buf, s, out=buf)
        np.abs(buf, out=buf)
        np.multiply(w, buf, out=buf)
        return float(np.sum(buf))

    best = (objective(total), u.copy(), v.copy())
    eps = 1e-2 / k  # IRLS smoothing, in density units; halved each outer step down to 1e-6 / k
    for _ in range(int(iterations)):
        np.subtract(total, target, out=buf)
        np.abs(buf, out=buf)
        np.maximum(buf, eps, out=buf)
        np.divide(w, buf, out=c)
        np.take(c, in_b, out=c_b, mode="clip")
        den_a = np.bincount(ia, c, na)
        den_b = np.bincount(ib_b, c_b, nb)
        has_a, has_b = den_a > 0, den_b > 0
        all_a, all_b = bool(has_a.all()), bool(has_b.all())
        for _ in range(inner):
            np.subtract(target, vb, out=buf)
            np.multiply(c, buf, out=buf)
            num = np.bincount(ia, buf, na)
            if all_a:
                np.clip(num / den_a, lo, hi, out=u)
            else:
                u[has_a] = np.clip(num[has_a] / den_a[has_a], lo, hi)
            if not fixed_b:
                np.take(u, ia_b, out=ua_b, mode="clip")
                np.subtract(target_b, ua_b, out=buf_b)
                np.multiply(c_b, buf_b, out=buf_b)
                num = np.bincount(ib_b, buf_b, nb)
                if all_b:
                    np.clip(num / den_b, lo, hi, out=v)
                else:
                    v[has_b] = np.clip(num[has_b] / den_b[has_b], lo, hi)
                np.take(v, ib, out=vb, mode="clip")
        np.take(u, ia, out=ua, mode="clip")
        np.add(ua, vb, out=total)
        obj = objective(total)
        if obj < best[0]:
            best = (obj, u.copy(), v.copy())
        if eps <= 1e-6 / k and obj > best[0] * (1 - 1e-9):
            break  # smoothing at its floor and no progress
        eps = max(0.5 * eps, 1e-6 / k)
    return best[1], best[2], best[0]


def strands_from_density(
    density,
    *,
    edges: np.ndarray,
    start: float,
    stop: float,
    diameter: float,
    max_gap: float,
    max_gap_change: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Strand positions whose gaps realise a strand density ``u(t)`` [1/mm] along a walk.

    One strand per unit of the density's integral: the first strand lies where
    ``int_start^x u = 1/2`` (half a gap in from the edge), each next one where the integral has
    grown by 1, so the gap ``L`` satisfies ``1/L = mean of u over the gap`` (a density within
    ``[1/max_gap, 1/D]`` gives gaps within ``[D, max_gap]``). With ``max_gap_change`` each gap
    is then kept within that of the previous one (walking forward).

    Parameters
    ----------
    density : (B,) float [1/mm]
        Density per bin; held at the end values beyond the bins.
    edges : (B + 1,) float [mm]
        Bin edges along the walk direction (increasing).
    start, stop : float [mm]
        The walk's extent (the region's edges along the direction).
    diameter, max_gap : float [mm]
    max_gap_change : float [mm], optional

    Returns
    -------
    positions : (K,) float64 [mm]
    spacings : (K,) float64 [mm]
        The gap after each strand (the last one repeats the one before it).
    """
    d = _check_diameter(diameter)
    u = np.asarray(density, dtype=np.float64)
    e = np.asarray(edges, dtype=np.float64)
    if e.shape != (u.size + 1,):
        raise ValueError(f"{u.size} densities need {u.size + 1} bin edges, got {e.shape}")
    start, stop = float(start), float(stop)
    if not (math.isfinite(start) and math.isfinite(stop)) or stop < start:
        raise ValueError(f"walk must go from start to a stop at or after it, got {start}..{stop}")
    lo_e, hi_e = min(e[0], start) - 1.0, max(e[-1], stop) + 1.0
    grid = np.concatenate([[lo_e], e, [hi_e]])
    dens = np.concatenate([[u[0]], u, [u[-1]]])
    cum = np.concatenate([[0.0], np.cumsum(dens * np.diff(grid))])
    c0 = float(np.interp(start, grid, cum))
    c1 = float(np.interp(stop, grid, cum))
    if max_gap_change is None:
        targets = c0 + 0.5 + np.arange(max(1, int(math.floor(c1 - c0 - 0.5)) + 1))
        x = np.interp(targets, cum, grid)
        if x[0] > stop:  # narrower than half a gap: one strand in the middle
            x = np.array([0.5 * (start + stop)])
        gaps = np.clip(np.diff(x), d, max_gap)
        x = x[0] + np.concatenate([[0.0], np.cumsum(gaps)])
    else:
        step = float(max_gap_change)
        if not (math.isfinite(step) and step >= 0):
            raise ValueError(f"max gap change must be a number of mm >= 0, got {max_gap_change!r}")
        x0 = float(np.interp(c0 + 0.5, cum, grid))
        xs = [x0 if x0 <= stop else 0.5 * (start + stop)]
        gap = None
        while True:
            here = xs[-1]
            want = float(np.interp(np.interp(here, grid, cum) + 1.0, cum, grid)) - here
            want = min(max(want, d), max_gap)
            gap = want if gap is None else min(max(want, gap - step), gap + step)
            if here + gap > stop + 1e-9:
                break
            xs.append(here + gap)
        x = np.asarray(xs)
        gaps = np.diff(x)
    if gaps.size:
        spacings = np.concatenate([gaps, gaps[-1:]])
    else:
        edge = float(np.interp(x[0], grid[1:], dens[1:]))
        spacings = np.array([min(max(1.0 / edge, d), max_gap)])
    return x, spacings
