"""Quantised images, mean profiles and adaptive segmented Bezier fits (Ahsan et al. 2.2-2.3).

* :func:`quantize` maps grey values to ``l`` levels (the paper uses ``l = 8``);
* :func:`mean_profiles` gives the column and row means ``P_x`` and ``P_y`` of a quantised slice;
* :func:`fit_bezier` is Algorithm 1: the profile's samples ``(x_j, P_j)`` are the control points
  of Bezier curves; a segment starts with ``s`` points and grows by ``s - 1`` points at a time
  while the mean squared distance between its control points and the curve (eq. 2) stays under
  ``E_thr``; the next segment starts at the last point of the previous one, so the curves join
  (C0 continuity: a Bezier curve passes through its end control points).

Because the control points' x are evenly spaced, the curve's x is linear in ``u``
(``x(u) = x_0 + n u``, the linear precision of the Bernstein basis), so the curve is a function
of x and :meth:`BezierFit.evaluate` takes positions in samples directly.

One deliberate reading of Algorithm 1: its pseudo-code grows the segment and then tests the
error, so the segment it keeps can be the first one over ``E_thr``; here the last extension that
stayed under ``E_thr`` is kept (the text's "grown while the error stays under E_thr").
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.special import gammaln, xlog1py, xlogy


def quantize(image, levels: int = 8, *, mask=None, value_range=None) -> np.ndarray:
    """Quantise grey values into ``levels`` equal-width bins between the minimum and maximum.

    Parameters
    ----------
    image : array of numbers
    levels : int
        Number of levels ``l`` (>= 2).
    mask : bool array like ``image``, optional
        Only these voxels set the range (others are quantised too, clipped to it).
    value_range : (lo, hi), optional
        Grey-value range mapped onto the levels (default: min and max of the masked image).

    Returns
    -------
    q : int32 array like ``image``
        Values ``0 .. levels - 1``; ``floor(l (v - lo) / (hi - lo))``, the top value in the top
        level.
    """
    levels = int(levels)
    if levels < 2:
        raise ValueError(f"quantisation needs at least 2 levels, got {levels}")
    raw = np.asarray(image)
    values = raw if mask is None else raw[np.asarray(mask, dtype=bool)]
    if values.size == 0:
        raise ValueError("nothing to quantise: the image (or its mask) is empty")
    lo, hi = (float(values.min()), float(values.max())) if value_range is None else value_range
    if not hi > lo:
        return np.zeros(raw.shape, dtype=np.int32)
    if raw.dtype.kind in "ub" and raw.dtype.itemsize <= 2:
        # 8- and 16-bit scans: the same formula on each possible value, then a table lookup
        table = np.arange(2 ** (8 * raw.dtype.itemsize), dtype=np.float64)
        q = np.clip(np.floor(levels * (table - lo) / (hi - lo)), 0, levels - 1).astype(np.int32)
        return q[raw.astype(np.intp) if raw.dtype == bool else raw]
    img = raw.astype(np.float64)
    q = np.floor(levels * (img - lo) / (hi - lo))
    return np.clip(q, 0, levels - 1).astype(np.int32)


def mean_profiles(image2d) -> tuple[np.ndarray, np.ndarray]:
    """Mean profiles of a 2-D image ``[y, x]``.

    Returns
    -------
    profile_x : (X,) float64
        ``profile_x[k]`` = mean of column ``k`` (``P_x``, a function of x).
    profile_y : (Y,) float64
        ``profile_y[j]`` = mean of row ``j`` (``P_y``, a function of y).
    """
    img = np.asarray(image2d, dtype=np.float64)
    if img.ndim == 3 and img.shape[0] == 1:
        img = img[0]
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"mean profiles need one 2-D image, got shape {img.shape}")
    return img.mean(axis=0), img.mean(axis=1)


@lru_cache(maxsize=4096)
def _log_binomial(n: int) -> np.ndarray:
    """``log C(n, i)`` for ``i = 0 .. n`` (read-only, one array per degree)."""
    i = np.arange(n + 1, dtype=np.float64)
    out = gammaln(n + 1.0) - gammaln(i + 1.0) - gammaln(n - i + 1.0)
    out.setflags(write=False)
    return out


def _bernstein(n: int, u: np.ndarray) -> np.ndarray:
    """Bernstein basis ``B_{i,n}(u)``, shape ``(len(u), n + 1)``.

    Evaluated in log space, ``exp(log C(n, i) + i log u + (n - i) log(1 - u))``, so it stays
    finite for large ``n`` (where ``C(n, i)`` overflows and ``u^i`` underflows); ``0 log 0 = 0``
    gives the exact end values at ``u = 0`` and ``u = 1``.
    """
    u = np.asarray(u, dtype=np.float64)[:, None]
    i = np.arange(n + 1, dtype=np.float64)[None, :]
    return np.exp(_log_binomial(n)[None, :] + xlogy(i, u) + xlog1py(n - i, -u))


@lru_cache(maxsize=64)
def _bernstein_nodes(n: int) -> np.ndarray:
    """The basis at the control points' parameters ``u_i = i / n``: one matrix per degree."""
    out = _bernstein(n, np.arange(n + 1) / n)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, kw_only=True)
class BezierSegment:
    """One Bezier curve of a fit.

    Attributes
    ----------
    start, stop : int
        First and last sample of the segment (inclusive; ``stop`` is the next one's ``start``).
    control_points : (n + 1, 2) float64
        ``(x, value)`` pairs: the profile's samples ``start .. stop``. Degree ``n = stop - start``.
    mse : float
        Eq. 2: mean squared distance between the control points and the curve at ``u_i = i/n``.
    """

    start: int
    stop: int
    control_points: np.ndarray
    mse: float

    @property
    def degree(self) -> int:
        return self.stop - self.start

    def evaluate(self, x) -> np.ndarray:
        """Curve value at sample positions ``x`` in ``[start, stop]``."""
        x = np.asarray(x, dtype=np.float64)
        if self.degree == 0:
            return np.full(x.shape, self.control_points[0, 1])
        u = np.clip((x.ravel() - self.start) / self.degree, 0.0, 1.0)
        return (_bernstein(self.degree, u) @ self.control_points[:, 1]).reshape(x.shape)


def _segment(profile: np.ndarray, start: int, stop: int) -> BezierSegment:
    x = np.arange(start, stop + 1, dtype=np.float64)
    pts = np.column_stack([x, profile[start : stop + 1]])
    n = stop - start
    if n == 0:
        return BezierSegment(start=start, stop=stop, control_points=pts, mse=0.0)
    curve = _bernstein_nodes(n) @ pts
    mse = float(np.mean(np.sum((pts - curve) ** 2, axis=1)))
    return BezierSegment(start=start, stop=stop, control_points=pts, mse=mse)


@dataclass(frozen=True, kw_only=True)
class BezierFit:
    """Adaptive segmented Bezier fit of a profile (Ahsan et al. Algorithm 1).

    Attributes
    ----------
    segments : list of BezierSegment
        Consecutive curves; ``segments[k].stop == segments[k + 1].start``.
    initial_points : int
        ``s``, points in a new segment.
    mse_threshold : float
        ``E_thr`` [level^2 when the profile is in quantisation levels].
    length : int
        Samples in the profile.
    """

    segments: list
    initial_points: int
    mse_threshold: float
    length: int

    def evaluate(self, t) -> np.ndarray:
        """Fitted value at positions ``t`` (samples, ``0 .. length - 1``, float array ok)."""
        t = np.asarray(t, dtype=np.float64)
        if t.size and (np.nanmin(t) < 0 or np.nanmax(t) > self.length - 1 or np.isnan(t).any()):
            raise ValueError(f"positions must lie in 0..{self.length - 1} samples")
        flat = t.ravel()
        out = np.empty(flat.shape)
        stops = np.array([s.stop for s in self.segments])
        which = np.minimum(np.searchsorted(stops, flat, side="left"), len(self.segments) - 1)
        for k in np.unique(which):
            sel = which == k
            out[sel] = self.segments[k].evaluate(flat[sel])
        return out.reshape(t.shape)

    def samples(self) -> np.ndarray:
        """The fitted curve at the samples ``0 .. length - 1``: :meth:`evaluate` of them.

        At whole samples a segment's parameters are its control points' ``u_i = i / n``, so the
        curve there is one (cached) basis matrix per degree times the control values.
        """
        out = np.empty(self.length)
        for s in self.segments:
            if s.degree == 0:
                out[s.start] = s.control_points[0, 1]
            else:
                out[s.start : s.stop + 1] = _bernstein_nodes(s.degree) @ s.control_points[:, 1]
        return out

    def to_dict(self) -> dict:
        """JSON-ready description (segments with their sample ranges and control points)."""
        return {
            "initial_points": self.initial_points,
            "mse_threshold": self.mse_threshold,
            "length": self.length,
            "segments": [
                {
                    "start": s.start,
                    "stop": s.stop,
                    "degree": s.degree,
                    "mse": s.mse,
                    "control_points": s.control_points.tolist(),
                }
                for s in self.segments
            ],
        }


def fit_bezier(profile, *, initial_points: int = 4, mse_threshold: float = 0.01) -> BezierFit:
    """Fit connected Bezier segments to a profile (Ahsan et al. Algorithm 1).

    Parameters
    ----------
    profile : (N,) float
        Samples at positions ``0 .. N - 1``.
    initial_points : int
        ``s >= 2``: points in a new segment; a segment grows by ``s - 1`` points at a time.
    mse_threshold : float
        ``E_thr > 0``: a segment grows while its eq.-2 error stays below this.

    Returns
    -------
    BezierFit
    """
    p = np.asarray(profile, dtype=np.float64)
    if p.ndim != 1 or p.size == 0:
        raise ValueError(f"a profile is a 1-D array of samples, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("the profile holds NaN or infinite values")
    s = int(initial_points)
    if s < 2:
        raise ValueError(f"initial_points (s) must be >= 2, got {initial_points}")
    e = float(mse_threshold)
    if not (np.isfinite(e) and e > 0):
        raise ValueError(f"mse_threshold (E_thr) must be > 0, got {mse_threshold}")
    last = p.size - 1
    segments = []
    start = 0
    if last == 0:
        segments.append(_segment(p, 0, 0))
    while start < last:
        stop = min(start + s - 1, last)
        seg = _segment(p, start, stop)
        while seg.mse < e and stop < last:
            grown = _segment(p, start, min(stop + s - 1, last))
            if grown.mse >= e:
                break
            seg, stop = grown, grown.stop
        segments.append(seg)
        start = stop
    return BezierFit(segments=segments, initial_points=s, mse_threshold=e, length=p.size)
