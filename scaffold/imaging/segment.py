"""Bone / pore segmentation of a grey-value volume.

Threshold methods are a registry (:data:`THRESHOLDS`): ``'otsu'`` (default), a number,
``'multi-otsu:K'`` (K classes; bone is the brightest class) and ``'gradient'``, the seed's
partial-volume-aware choice (Shi et al. 2018, section II, after Rajon et al. 2006): the
threshold at which the segmentation boundary coincides with the maximum of the gradient
magnitude. Bone is ``value > threshold`` (``<=`` with ``invert=True``, for images where bone
is dark).

For volumes read slab by slab, :func:`threshold_histogram` histograms each slab as
scikit-image histograms the whole volume (256 bins between the volume's float32 minimum and
maximum), and :func:`threshold_from_histogram` turns the summed counts into the threshold that
:func:`segment` would choose on the whole volume ('otsu', 'multi-otsu:K' and numbers; 'gradient'
needs the gradients, not a histogram). :func:`check_threshold` refuses a threshold that makes no
sense for the image's dtype and grey range, on either path, and :func:`hu_threshold_note` says,
from a histogram in Hounsfield units, when a segmentation took soft tissue for bone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scaffold.imaging.volume import Volume


@dataclass(frozen=True, kw_only=True)
class Segmentation:
    """A binary segmentation.

    Attributes
    ----------
    mask : (Z, Y, X) bool
        True = bone (solid), False = pore / marrow.
    threshold : float
        Grey value used (bone is above it, or at/below it when ``inverted``).
    method : str
        ``'otsu'``, ``'number'``, ``'multi-otsu:K'`` or ``'gradient'``.
    inverted : bool
        Whether bone was taken as the dark phase.
    smooth_sigma : float
        Gaussian smoothing applied before thresholding, in voxels (0 = none).
    """

    mask: np.ndarray
    threshold: float
    method: str
    inverted: bool = False
    smooth_sigma: float = 0.0


def _otsu(image: np.ndarray, roi: np.ndarray | None) -> float:
    from skimage.filters import threshold_otsu

    return float(threshold_otsu(image if roi is None else image[roi]))


def _multi_otsu(classes: int):
    def threshold(image: np.ndarray, roi: np.ndarray | None) -> float:
        from skimage.filters import threshold_multiotsu

        values = image if roi is None else image[roi]
        if len(np.unique(values)) < classes:
            raise ValueError(
                f"multi-otsu:{classes} needs at least {classes} distinct grey values, "
                f"the image has {len(np.unique(values))}"
            )
        return float(threshold_multiotsu(values, classes=classes)[-1])

    return threshold


def gradient_threshold(image: np.ndarray, *, mask: np.ndarray | None = None, bins: int = 256):
    """The grey value at which the mean gradient magnitude is largest (partial-volume aware).

    Voxels are binned by grey value; for each bin the mean gradient magnitude (Gaussian
    derivative, sigma 1 voxel) of its voxels is the mean gradient on the iso-surface at that
    value. Between two phases blurred by the scanner's point-spread function this peaks at the
    half-way value, where the boundary lies; the threshold is the centre of the bins within 3 %
    of the peak (the middle of a plateau). The search is limited to the range between the mean
    values of the two Otsu classes, so flat noisy regions do not win.

    Parameters
    ----------
    image : (Z, Y, X) or (Y, X) float
    mask : bool array like ``image``, optional
        Voxels to use (default all).
    bins : int
        Number of grey-value bins between the two class means.

    Returns
    -------
    threshold : float
    """
    from scipy import ndimage
    from skimage.filters import threshold_otsu

    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 3 and img.shape[0] == 1:
        grad = ndimage.gaussian_gradient_magnitude(img[0], sigma=1.0)[np.newaxis]
    else:
        grad = ndimage.gaussian_gradient_magnitude(img, sigma=1.0)
    values = img if mask is None else img[mask]
    g = grad if mask is None else grad[mask]
    values, g = values.ravel(), g.ravel()
    t0 = threshold_otsu(values)
    lo, hi = float(values[values <= t0].mean()), float(values[values > t0].mean())
    if not hi > lo:
        raise ValueError("the image has a single grey value; no threshold separates two phases")
    edges = np.linspace(lo, hi, bins + 1)
    idx = np.digitize(values, edges) - 1
    keep = (idx >= 0) & (idx < bins)
    count = np.bincount(idx[keep], minlength=bins).astype(np.float64)
    total = np.bincount(idx[keep], weights=g[keep], minlength=bins)
    enough = count >= max(10, 1e-4 * values.size)
    if not enough.any():
        raise ValueError(
            "too few voxels between the two phases to locate the gradient maximum; "
            "use --threshold otsu or a number"
        )
    mean_g = np.where(enough, total / np.maximum(count, 1), -np.inf)
    # Light smoothing of the curve over 3 bins (noise in sparsely filled bins).
    smooth = np.convolve(np.where(enough, mean_g, 0.0), np.ones(3) / 3, mode="same")
    smooth = np.where(enough, smooth, -np.inf)
    # The centre of the grey values where the gradient is (within 3 %) at its maximum: a sharp
    # peak gives the peak, a plateau (a blurred step sampled by few voxel values) its middle.
    centres = 0.5 * (edges[:-1] + edges[1:])
    top = smooth >= smooth.max() - 0.03 * abs(smooth.max())
    return float(centres[top].mean())


def _gradient(image: np.ndarray, roi: np.ndarray | None) -> float:
    return gradient_threshold(image, mask=roi)


def parse_threshold(threshold):
    """``(method name, function(image, roi) -> threshold)`` for a threshold spec.

    Raises
    ------
    ValueError
        For an unknown name, listing the valid ones.
    """
    if isinstance(threshold, (int, float, np.integer, np.floating)) and not isinstance(
        threshold, bool
    ):
        t = float(threshold)
        if not np.isfinite(t):
            raise ValueError(f"threshold must be finite, got {threshold}")
        return "number", lambda image, roi: t
    text = str(threshold).strip().lower()
    if text in THRESHOLDS:
        return text, THRESHOLDS[text]
    if text.startswith("multi-otsu:"):
        k = text.split(":", 1)[1]
        if not k.isdigit() or not 2 <= int(k) <= 5:
            raise ValueError(f"multi-otsu:K needs K = 2..5 classes, got {threshold!r}")
        return f"multi-otsu:{int(k)}", _multi_otsu(int(k))
    try:
        return parse_threshold(float(text))
    except ValueError:
        pass
    raise ValueError(
        f"unknown threshold {threshold!r}; valid: {', '.join(THRESHOLDS)}, multi-otsu:K, "
        "or a grey value"
    )


THRESHOLDS = {"otsu": _otsu, "gradient": _gradient}
"""Named automatic thresholds (plus ``multi-otsu:K`` and numbers, parsed by :func:`segment`)."""

HISTOGRAM_BINS = 256
"""Bins of the grey-value histogram Otsu and multi-Otsu use (scikit-image's default)."""

SOFT_TISSUE_HU = (-200.0, 150.0)
"""Soft tissue in CT Hounsfield units (fat about -100, muscle and marrow about +40; bone is
roughly +150 HU and up)."""


def check_threshold(threshold, *, dtype, value_range, invert: bool = False) -> str:
    """Refuse a threshold that makes no sense for an image of this dtype and grey range.

    Parameters
    ----------
    threshold : {'otsu', 'gradient'}, 'multi-otsu:K' or float
        As :func:`segment` takes it.
    dtype : numpy dtype
        The image's stored dtype (before the float32 conversion).
    value_range : (lo, hi) float
        Minimum and maximum grey value of the voxels thresholded (the ROI's, after smoothing).
    invert : bool
        Bone is the dark phase.

    Returns
    -------
    method : str
        The method name, as :attr:`Segmentation.method`.

    Raises
    ------
    ValueError
        One line saying what was received and what is allowed: a dtype that is not bool,
        integer or float; non-finite grey values; a single grey value; a boolean image with
        ``multi-otsu:K`` for K >= 3; a number outside the grey range (the segmentation would
        be empty or all bone).
    """
    method, choose = parse_threshold(threshold)
    dtype = np.dtype(dtype)
    if dtype.kind not in "biuf":
        raise ValueError(
            f"segmentation needs real grey values (bool, integer or float), got dtype {dtype}"
        )
    lo, hi = (float(v) for v in value_range)
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise ValueError(
            f"the grey values run {lo:g} to {hi:g}: the image holds NaN or infinite values; "
            "only finite grey values can be thresholded"
        )
    if lo == hi:
        raise ValueError(
            f"the image has a single grey value ({lo:g}); nothing to separate into bone and pores"
        )
    if method != "number":
        if method.startswith("multi-otsu") and dtype.kind == "b":
            k = int(method.split(":")[1])
            if k > 2:
                raise ValueError(
                    f"{method} needs at least {k} distinct grey values; a boolean image has 2 "
                    "(False, True): use --threshold otsu or 0.5"
                )
        return method
    t = float(choose(None, None))
    if not lo <= t < hi:
        empty = (t >= hi) != bool(invert)
        side = "at or below" if invert else "above"
        what = "empty" if empty else "all bone"
        raise ValueError(
            f"threshold {t:g} is outside the image's grey range {lo:g} to {hi:g} ({dtype}): the "
            f"segmentation is {what} (bone is {side} the threshold); a numeric threshold must "
            f"lie in [{lo:g}, {hi:g})"
        )
    return method


def threshold_histogram(values, *, value_range, bins: int = HISTOGRAM_BINS):
    """Histogram of grey values as :func:`segment`'s Otsu sees them, for summing over slabs.

    Parameters
    ----------
    values : array of numbers
        One slab's grey values (those inside the ROI), any dtype; taken as float32 like
        :func:`segment` takes them (smooth them first if the segmentation smooths).
    value_range : (lo, hi) float
        The whole volume's (ROI's) minimum and maximum after the float32 conversion.
    bins : int
        Number of bins (256, as scikit-image's Otsu uses).

    Returns
    -------
    counts : (bins,) int64
        Add the counts of all slabs.
    edges : (bins + 1,) float32
        The same for every slab of a volume.
    """
    v = np.asarray(values)
    if v.dtype != np.float32:
        v = v.astype(np.float32)
    lo, hi = np.float32(value_range[0]), np.float32(value_range[1])
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ValueError(f"value_range must be finite with lo <= hi, got {tuple(value_range)}")
    counts, edges = np.histogram(v.ravel(), bins=int(bins), range=(lo, hi))
    return counts, edges


def threshold_from_histogram(method, counts, edges) -> float:
    """The threshold :func:`segment` chooses, from the whole volume's grey-value histogram.

    Parameters
    ----------
    method : {'otsu'}, 'multi-otsu:K' or float
        ``'gradient'`` is refused: it needs the gradient magnitude at every voxel (binned by
        grey value together with the counts), which a histogram does not hold.
    counts : (B,) int
        Summed :func:`threshold_histogram` counts of all slabs.
    edges : (B + 1,) float32
        The edges :func:`threshold_histogram` returned.

    Returns
    -------
    threshold : float
        Equal to ``segment(volume, threshold=method).threshold`` when the histogram is the
        whole volume's (ROI's), 256 bins between its float32 minimum and maximum.
    """
    name, choose = parse_threshold(method)
    counts = np.asarray(counts)
    edges = np.asarray(edges)
    if counts.ndim != 1 or edges.shape != (counts.size + 1,):
        raise ValueError(
            f"a histogram needs B counts and B + 1 edges, got {counts.shape} counts and "
            f"{edges.shape} edges"
        )
    if counts.size == 0 or (counts < 0).any() or counts.sum() == 0:
        raise ValueError("the histogram is empty or has negative counts")
    if name == "number":
        return float(choose(None, None))
    if name == "gradient":
        raise ValueError(
            "threshold 'gradient' needs the gradient magnitude of every voxel, not a "
            "histogram; valid here: otsu, multi-otsu:K or a grey value"
        )
    from skimage.filters import threshold_multiotsu, threshold_otsu

    centres = (edges[:-1] + edges[1:]) / 2.0
    if name == "otsu":
        return float(threshold_otsu(hist=(counts, centres)))
    k = int(name.split(":")[1])
    occupied = int(np.count_nonzero(counts))
    if occupied < k:
        raise ValueError(
            f"{name} needs at least {k} distinct grey values, the histogram has {occupied} "
            "occupied bins"
        )
    prob = counts / counts.sum()  # as scikit-image normalises the whole image's histogram
    return float(threshold_multiotsu(hist=(prob, centres), classes=k)[-1])


def _count_between(counts, edges, lo, hi) -> float:
    """Counts between ``lo`` and ``hi``, spreading each bin's count evenly over its width."""
    a, b = edges[:-1], edges[1:]
    width = np.maximum(b - a, np.finfo(np.float64).tiny)
    overlap = np.clip(np.minimum(b, hi) - np.maximum(a, lo), 0.0, None) / width
    return float((counts * np.minimum(overlap, 1.0)).sum())


def hu_threshold_note(counts, edges, threshold: float, inverted: bool = False) -> str | None:
    """A note when a segmentation in Hounsfield units took soft tissue for bone, else None.

    The note is returned when most (over half) of the voxels called bone lie in the soft-tissue
    band :data:`SOFT_TISSUE_HU`: a threshold that separates air from soft tissue. On air/bone
    data an Otsu threshold far below bone is right (the voxels above it are bone) and gives no
    note.

    Parameters
    ----------
    counts : (B,) int
        Histogram of the voxels thresholded (inside the ROI), e.g. the summed
        :func:`threshold_histogram` counts, in any binning.
    edges : (B + 1,) float [HU]
        Increasing bin edges; a bin's count is taken as spread evenly over it.
    threshold : float [HU]
    inverted : bool
        Bone was taken as the dark phase (``value <= threshold``).

    Returns
    -------
    str or None
    """
    counts = np.asarray(counts, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.float64)
    if counts.ndim != 1 or edges.shape != (counts.size + 1,) or (np.diff(edges) < 0).any():
        raise ValueError(
            f"a histogram needs B counts and B + 1 increasing edges, got {counts.shape} counts "
            f"and {edges.shape} edges"
        )
    t = float(threshold)
    bone = (-np.inf, t) if inverted else (t, np.inf)
    called = _count_between(counts, edges, *bone)
    if called <= 0:
        return None
    lo, hi = max(bone[0], SOFT_TISSUE_HU[0]), min(bone[1], SOFT_TISSUE_HU[1])
    soft = _count_between(counts, edges, lo, hi) if hi > lo else 0.0
    share = soft / called
    if share <= 0.5:
        return None
    side = "at or below" if inverted else "above"
    return (
        f"{100 * share:.0f}% of the voxels {side} the threshold {t:.0f} HU (called bone) lie in "
        f"the soft-tissue band {SOFT_TISSUE_HU[0]:+.0f}..{SOFT_TISSUE_HU[1]:+.0f} HU: the "
        "threshold separates air from soft tissue, not soft tissue from bone (about +150 HU "
        "and up); for bone try --threshold multi-otsu:3 or a value in HU"
    )


def segment(
    volume: Volume | np.ndarray,
    *,
    threshold="otsu",
    smooth_sigma: float = 0.0,
    invert: bool = False,
    roi: np.ndarray | None = None,
) -> Segmentation:
    """Segment bone from pore space by a global threshold.

    Parameters
    ----------
    volume : Volume or (Z, Y, X) array
    threshold : {'otsu', 'gradient'}, 'multi-otsu:K' or float
        How to choose the threshold (see the module docstring), or the grey value itself.
    smooth_sigma : float
        Gaussian smoothing before thresholding, in voxels (0 = none; in-plane only for one slice).
    invert : bool
        Bone is the dark phase (``value <= threshold``).
    roi : (Z, Y, X) bool, optional
        Voxels the automatic threshold is computed from (default all). The mask covers the whole
        volume; callers restrict measures to the ROI.

    Returns
    -------
    Segmentation

    Raises
    ------
    ValueError
        An unknown threshold, a threshold that makes no sense for the image's dtype or grey
        range (see :func:`check_threshold`), or a segmentation that is empty or all bone.
    """
    data = volume.data if isinstance(volume, Volume) else np.asarray(volume)
    if data.ndim == 2:
        data = data[np.newaxis]
    smooth_sigma = float(smooth_sigma)
    if not (np.isfinite(smooth_sigma) and smooth_sigma >= 0):
        raise ValueError(f"smooth_sigma must be >= 0 voxels, got {smooth_sigma}")
    method, choose = parse_threshold(threshold)
    if data.dtype.kind not in "biuf":
        raise ValueError(
            f"segmentation needs real grey values (bool, integer or float), got dtype {data.dtype}"
        )
    img = data.astype(np.float32) if data.dtype != np.float32 else data
    if smooth_sigma > 0:
        from scipy import ndimage

        sigma = (0.0, smooth_sigma, smooth_sigma) if img.shape[0] == 1 else smooth_sigma
        img = ndimage.gaussian_filter(img, sigma=sigma)
    if roi is not None and roi.shape != img.shape:
        raise ValueError(f"ROI shape {roi.shape} does not match the image {img.shape}")
    values = img if roi is None else img[roi]
    if values.size == 0:
        raise ValueError("the region of interest is empty")
    check_threshold(
        threshold,
        dtype=data.dtype,
        value_range=(values.min(), values.max()),
        invert=invert,
    )
    t = choose(img, roi)
    mask = img <= t if invert else img > t
    inside = mask if roi is None else mask[roi]
    n_bone, n = int(np.count_nonzero(inside)), inside.size
    side = "at or below" if invert else "above"
    if n_bone == 0:
        raise ValueError(
            f"the segmentation is empty: no voxel is {side} the threshold {t:g} "
            f"(grey values {values.min():g} to {values.max():g}); check --threshold / --invert"
        )
    if n_bone == n:
        raise ValueError(
            f"the segmentation is all bone: every voxel is {side} the threshold {t:g} "
            f"(grey values {values.min():g} to {values.max():g}); check --threshold / --invert"
        )
    return Segmentation(
        mask=mask,
        threshold=float(t),
        method=method,
        inverted=bool(invert),
        smooth_sigma=smooth_sigma,
    )
