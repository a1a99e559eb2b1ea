"""Grey-level co-occurrence (GLCM) texture features, IBSI definitions (Shi et al. eqs. 4-7).

Co-occurrences are counted here in NumPy (shifted copies of the volume, ``np.bincount`` on the
pair code ``i * n + j``), symmetric (each pair counted in both orders), with the Image Biomarker
Standardisation Initiative's offsets (IBSI, Zwanenburg et al. 2020, "Grey level co-occurrence
based features"): a distance ``d`` is taken along each lattice direction, ``d * (dz, dy, dx)``,
so that every offset lies at Chebyshev distance ``d``. At ``d = 2`` the 45-degree offset is
``(dy, dx) = (-2, 2)``; :func:`skimage.feature.graycomatrix` rounds ``2 sin 45`` and
``2 cos 45`` to one pixel each, which made contrast at ``d >= 2`` too low.

Directions, in array indices ``[z, y, x]`` with row 0 of a slice drawn at the top (as IBSI's
figure of the four 2-D matrices and scikit-image draw it):

* 2-D, :data:`ANGLES_2D`: 0 deg = ``(0, 1)`` (along +x), 45 deg = ``(-1, 1)`` (up and right),
  90 deg = ``(-1, 0)`` (up), 135 deg = ``(-1, -1)``, as ``(dy, dx)``. Matrices are symmetric, so
  an angle and the angle + 180 deg are the same direction; no other angle has a lattice direction.
  (scikit-image measures its angles towards +row: its 45 deg is the 135 deg here; the
  averages over the four directions are the same.)
* 3-D, :data:`DIRECTIONS_3D`: the 13 directions of the 26-neighbourhood, the four in-plane ones
  and the nine with ``dz = 1``.

Features, from the joint probabilities ``P(i, j)`` of one matrix:

* ``contrast`` = sum (i - j)^2 P(i, j)                                       (eq. 4)
* ``entropy`` (joint entropy) = -sum P log2 P                                (eq. 5, in bits)
* ``energy`` = angular second moment = sum P^2   (eq. 6 without its stray minus sign;
  scikit-image's "energy" is the square root of this)
* ``correlation`` = (sum i j P - mu_i mu_j) / (sigma_i sigma_j)             (eq. 7 as
  normalised by the standard deviations, the usual Haralick form)

Voxels outside the mask take no part (a pair counts only when both ends are inside). How the
matrices of several slices, directions and distances become one value is the aggregation,
a registry (:data:`AGGREGATIONS`) named after IBSI's six methods; the default,
``'2d-averaged'``, is the one this package has always reported.

Counts add: :func:`glcm_counts` of slabs of whole slices, merged with
:func:`merge_glcm_counts`, give exactly the counts of the whole volume, so the features of
:func:`glcm_features_from_counts` are the whole volume's (for the per-slice aggregations,
:func:`merge_glcm_features` merges the slabs' results instead, in less memory). See
:func:`glcm_counts` for what a slab must hold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FEATURES = ("contrast", "entropy", "energy", "correlation")
"""The features reported, in order."""

ANGLES_2D = {0.0: (0, 0, 1), 45.0: (0, -1, 1), 90.0: (0, -1, 0), 135.0: (0, -1, -1)}
"""In-plane angle [degrees] -> unit lattice direction ``(dz, dy, dx)``."""

DIRECTIONS_3D = (
    *ANGLES_2D.values(),
    *((1, dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)),
)
"""The 13 unit lattice directions ``(dz, dy, dx)`` of a 3-D GLCM (one of each +-pair)."""

_BLOCK_VOXELS = 1 << 22
"""Source voxels counted at once (bounds the int32 copy of the grey levels to 16 MB)."""

MODES = ("2d", "3d")
"""Kinds of counts: per slice with in-plane directions, or over the volume in 13 directions."""


@dataclass(frozen=True, kw_only=True)
class GlcmCounts:
    """Symmetric co-occurrence counts, the additive state from which GLCM features follow.

    Attributes
    ----------
    counts : int64 array
        ``'2d'``: ``(Z, n_distances, n_directions, levels, levels)``, one matrix per slice;
        ``'3d'``: ``(n_distances, 13, levels, levels)``, one matrix per direction over the volume.
        Each unordered voxel pair adds 1 to ``[i, j]`` and 1 to ``[j, i]``.
    mode : {'2d', '3d'}
    levels : int
    distances : tuple of int [voxels]
        Chebyshev distances.
    angles_deg : tuple of float or None
        The in-plane angles used (``'2d'``), in the order of the direction axis; None in 3-D.
    offsets_zyx : (n_distances, n_directions, 3) int
        The offset ``d * (dz, dy, dx)`` of each matrix.
    """

    counts: np.ndarray
    mode: str
    levels: int
    distances: tuple
    angles_deg: tuple | None
    offsets_zyx: np.ndarray


def _angle_direction(angle: float) -> float:
    """The key of :data:`ANGLES_2D` an angle [degrees] stands for (mod 180), or ValueError."""
    a = float(angle)
    if np.isfinite(a):
        r = a % 180.0
        for key in ANGLES_2D:
            if min(abs(r - key), abs(r - key - 180.0)) < 1e-9:
                return key
    allowed = ", ".join(f"{k:g}" for k in ANGLES_2D)
    raise ValueError(
        f"GLCM angle {angle!r} deg has no lattice direction; allowed: {allowed} (mod 180)"
    )


def glcm_offsets(*, distances=(1,), angles=None, mode: str = "2d"):
    """The IBSI offsets of a GLCM: ``d * (dz, dy, dx)`` for each distance and direction.

    Parameters
    ----------
    distances : sequence of int [voxels]
        Chebyshev distances (>= 1).
    angles : sequence of float [degrees], optional
        2-D only: a subset of 0, 45, 90, 135 (mod 180; default all four). Must be None in 3-D,
        which uses the 13 directions of :data:`DIRECTIONS_3D`.
    mode : {'2d', '3d'}

    Returns
    -------
    angles_deg : tuple of float or None
        The angles used (normalised to 0, 45, 90, 135), None in 3-D.
    offsets : (n_distances, n_directions, 3) int64
        ``[z, y, x]`` offsets, ``dz >= 0``.

    Raises
    ------
    ValueError
        An unknown mode, a distance < 1, an angle without a lattice direction, two angles
        naming the same direction, or angles given in 3-D.
    """
    if mode not in MODES:
        raise ValueError(f"unknown GLCM mode {mode!r}; valid: {', '.join(MODES)}")
    dist = [int(d) for d in distances]
    if not dist or min(dist) < 1 or any(int(d) != d for d in distances):
        raise ValueError(f"GLCM distances must be integers >= 1 pixel, got {list(distances)}")
    if len(set(dist)) != len(dist):
        raise ValueError(f"GLCM distances repeat: {dist}")
    if mode == "3d":
        if angles is not None:
            raise ValueError(
                f"3-D GLCM uses all 13 lattice directions; angles apply to 2-D only, "
                f"got angles {list(angles)}"
            )
        units, used = DIRECTIONS_3D, None
    else:
        asked = list(ANGLES_2D) if angles is None else list(angles)
        if not asked:
            raise ValueError("GLCM needs at least one angle")
        used = []
        for a in asked:
            key = _angle_direction(a)
            if key in used:
                raise ValueError(
                    f"GLCM angles {asked} name the {key:g} deg direction twice (mod 180)"
                )
            used.append(key)
        units, used = [ANGLES_2D[k] for k in used], tuple(used)
    offsets = np.array([[[d * c for c in u] for u in units] for d in dist], dtype=np.int64)
    return used, offsets


def _check_levels(img: np.ndarray, levels: int) -> int:
    levels = int(levels)
    if levels < 2:
        raise ValueError(f"GLCM needs at least 2 grey levels, got {levels}")
    if not np.issubdtype(img.dtype, np.integer):
        raise TypeError(f"GLCM needs integer grey levels (quantise first), got {img.dtype}")
    if img.size and (img.min() < 0 or img.max() >= levels):
        raise ValueError(f"grey levels must lie in 0..{levels - 1}, got {img.min()}..{img.max()}")
    return levels


def _pair_counts(q: np.ndarray, offsets: np.ndarray, n: int, n_src: int, per_slice: bool):
    """Ordered counts of pairs (source, source + offset) whose source slice is below ``n_src``,
    for each of ``offsets`` (M, 3) ``(dz >= 0, dy, dx)`` (:func:`kernels.imaging.glcm_pairs_kernel`,
    a Warp CPU pass). ``q`` is (Z, Y, X) int32 in ``0 .. n - 1``; returns (n_src, M, n, n)
    when ``per_slice`` (pairs within a slice), else (M, n, n), int64."""
    from kernels.imaging import glcm_pairs_kernel
    from scaffold.runtime.device import warp

    wp = warp()
    counts = np.zeros((n_src if per_slice else 1, len(offsets), n, n), np.int64)
    if n_src > 0 and q.shape[1] and q.shape[2]:
        wp.launch(
            glcm_pairs_kernel, dim=(n_src, q.shape[1]),
            inputs=[wp.array(q, dtype=wp.int32, device="cpu", copy=False),
                    wp.array(np.ascontiguousarray(offsets, np.int32), dtype=int, device="cpu"),
                    n, n_src, int(per_slice)],
            outputs=[wp.array(counts.reshape(-1), dtype=wp.int64, device="cpu", copy=False)],
            device="cpu",
        )  # fmt: skip
    return counts if per_slice else counts[0]


def glcm_counts(
    image,
    *,
    levels: int,
    distances=(1,),
    angles=None,
    mask=None,
    mode: str = "2d",
    halo: int = 0,
) -> GlcmCounts:
    """Symmetric co-occurrence counts of a volume or of one slab of whole slices.

    Parameters
    ----------
    image : (Z, Y, X) or (Y, X) int
        Grey levels in ``0 .. levels - 1`` (see :func:`scaffold.imaging.profiles.quantize`; a
        slab must be quantised with the whole volume's range).
    levels : int
        Number of grey levels (>= 2).
    distances : sequence of int [voxels]
        Chebyshev distances; each direction is scaled by ``d`` (IBSI).
    angles : sequence of float [degrees], optional
        2-D only, a subset of 0, 45, 90, 135 (mod 180); default all four. None in 3-D.
    mask : bool array like ``image``, optional
        Voxels that take part; a pair counts only when both ends are inside.
    mode : {'2d', '3d'}
        Pairs within each slice (one matrix per slice), or pairs in 13 directions over the
        volume (one matrix per direction).
    halo : int [slices]
        The last ``halo`` slices of ``image`` are context from the next slab: no pair starts
        there (in 2-D they are dropped), but in 3-D a pair may end there.

    Returns
    -------
    GlcmCounts

    Notes
    -----
    Slabs. Split the volume's slices into consecutive runs ``[z0, z1)``. For each, pass
    ``image[z0:z2]`` and ``mask[z0:z2]`` with ``z2 = min(z1 + max(distances), Z)`` and
    ``halo = z2 - z1``: the slab's own slices plus the ``max(distances)`` slices after it (fewer
    at the end of the volume). In 2-D the halo is not needed (``halo = 0``, ``z2 = z1`` is
    enough) but is accepted, so one slab serves both modes. :func:`merge_glcm_counts` of the
    slabs, in order, equals the whole volume's counts exactly, and so do the features.
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[np.newaxis]
    if img.ndim != 3:
        raise ValueError(f"expected a (Z, Y, X) or (Y, X) image, got shape {img.shape}")
    levels = _check_levels(img, levels)
    angles_used, offsets = glcm_offsets(distances=distances, angles=angles, mode=mode)
    halo = int(halo)
    if not 0 <= halo < img.shape[0]:
        raise ValueError(
            f"halo must be 0..{img.shape[0] - 1} slices (the slab holds {img.shape[0]}), got {halo}"
        )
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.size != img.size:
            raise ValueError(f"mask shape {mask.shape} does not match the image {img.shape}")
        mask = mask.reshape(img.shape)
    n_src = img.shape[0] - halo
    per_slice = mode == "2d"
    # Blocks of source slices bound the temporaries; each reads dz_max slices past its end.
    block = max(1, _BLOCK_VOXELS // max(1, img.shape[1] * img.shape[2]))
    dz_max = int(offsets[..., 0].max())
    blocks = []
    flat = offsets.reshape(-1, 3)
    for z0 in range(0, n_src, block):
        z1 = min(z0 + block, n_src)
        z2 = min(z1 + dz_max, img.shape[0])
        q = img[z0:z2].astype(np.int32)
        if mask is not None:
            q[~mask[z0:z2]] = levels  # outside: an extra level, dropped from the counts
        c = _pair_counts(q, flat, levels + 1, z1 - z0, per_slice)[..., :levels, :levels]
        blocks.append(c.reshape(*c.shape[:-3], *offsets.shape[:2], levels, levels))
    counts = np.concatenate(blocks, axis=0) if per_slice else np.sum(blocks, axis=0)
    counts = counts + np.swapaxes(counts, -1, -2)
    return GlcmCounts(
        counts=counts,
        mode=mode,
        levels=levels,
        distances=tuple(int(d) for d in distances),
        angles_deg=angles_used,
        offsets_zyx=offsets,
    )


def merge_glcm_counts(parts) -> GlcmCounts:
    """The counts of consecutive slabs as one: 2-D slices concatenated in order, 3-D summed.

    Parameters
    ----------
    parts : sequence of GlcmCounts
        From :func:`glcm_counts` of slabs taken as its Notes say, in slice order, all with the
        same mode, levels, distances and angles.

    Returns
    -------
    GlcmCounts
    """
    parts = list(parts)
    if not parts:
        raise ValueError("no GLCM counts to merge")
    first = parts[0]
    for p in parts[1:]:
        same = (p.mode, p.levels, p.distances, p.angles_deg) == (
            first.mode,
            first.levels,
            first.distances,
            first.angles_deg,
        )
        if not same:
            raise ValueError(
                "GLCM counts to merge differ: "
                f"{(first.mode, first.levels, first.distances, first.angles_deg)} and "
                f"{(p.mode, p.levels, p.distances, p.angles_deg)} (mode, levels, distances, angles)"
            )
    if first.mode == "2d":
        counts = np.concatenate([p.counts for p in parts], axis=0)
    else:
        counts = np.sum([p.counts for p in parts], axis=0)
    return GlcmCounts(
        counts=counts,
        mode=first.mode,
        levels=first.levels,
        distances=first.distances,
        angles_deg=first.angles_deg,
        offsets_zyx=first.offsets_zyx,
    )


def glcm_features_from_matrix(p: np.ndarray) -> dict:
    """IBSI contrast, joint entropy (log2), energy (ASM) and correlation of one ``P(i, j)``."""
    p = np.asarray(p, dtype=np.float64)
    total = p.sum()
    if total <= 0:
        return dict.fromkeys(FEATURES, float("nan"))
    if not np.isclose(total, 1.0, rtol=1e-9, atol=0.0):
        p = p / total
    levels = p.shape[0]
    i, j = np.meshgrid(np.arange(levels), np.arange(levels), indexing="ij")
    nz = p > 0
    mu_i, mu_j = float((i * p).sum()), float((j * p).sum())
    sd_i = float(np.sqrt(((i - mu_i) ** 2 * p).sum()))
    sd_j = float(np.sqrt(((j - mu_j) ** 2 * p).sum()))
    cov = float(((i - mu_i) * (j - mu_j) * p).sum())
    return {
        "contrast": float(((i - j) ** 2 * p).sum()),
        "entropy": float(-(p[nz] * np.log2(p[nz])).sum()),
        "energy": float((p**2).sum()),
        "correlation": cov / (sd_i * sd_j) if sd_i > 0 and sd_j > 0 else float("nan"),
    }


def _mean_of(matrices) -> dict:
    """Features of each non-empty matrix of an (..., L, L) stack, averaged (finite values only)."""
    flat = matrices.reshape(-1, *matrices.shape[-2:])
    vals = {f: [] for f in FEATURES}
    for m in flat:
        if m.sum() == 0:
            continue
        for f, v in glcm_features_from_matrix(m).items():
            vals[f].append(v)
    out = {}
    for f in FEATURES:
        v = np.asarray(vals[f], float)
        v = v[np.isfinite(v)]
        out[f] = float(v.mean()) if v.size else float("nan")
    return out


def _slice_means(per: list) -> tuple[dict, dict]:
    per_slice = {f: [d[f] for d in per] for f in FEATURES}
    out = {}
    for f in FEATURES:
        v = np.asarray(per_slice[f], float)
        out[f] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
    return out, per_slice


def _2d_averaged(c):
    return _slice_means([_mean_of(s) for s in c])


def _2d_slice_merged(c):
    return _slice_means([glcm_features_from_matrix(s.sum(axis=(0, 1))) for s in c])


def _25d_direction_merged(c):
    return _mean_of(c.sum(axis=0)), None


def _all_merged(c):
    return glcm_features_from_matrix(c.reshape(-1, *c.shape[-2:]).sum(axis=0)), None


def _3d_averaged(c):
    return _mean_of(c), None


AGGREGATIONS = {
    "2d-averaged": (
        "2d",
        "BTW3",
        _2d_averaged,
        "per slice: mean over directions and distances; volume: mean over slices",
    ),
    "2d-slice-merged": (
        "2d",
        "SUJT",
        _2d_slice_merged,
        "per slice: one matrix summed over directions and distances; volume: mean over slices",
    ),
    "2.5d-direction-merged": (
        "2d",
        "JJUI",
        _25d_direction_merged,
        "per direction and distance: one matrix summed over slices; mean over them",
    ),
    "2.5d-merged": (
        "2d",
        "ZW7Z",
        _all_merged,
        "one matrix summed over slices, directions and distances",
    ),
    "3d-averaged": (
        "3d",
        "ITBB",
        _3d_averaged,
        "per 3-D direction and distance: one matrix over the volume; mean over them",
    ),
    "3d-merged": (
        "3d",
        "IAZD",
        _all_merged,
        "one matrix over the volume, summed over the 13 directions and distances",
    ),
}
"""Aggregation name -> (counts mode, IBSI code, function, description). Averages skip empty
matrices (no pair in the mask) and non-finite values (correlation of a single grey level)."""


def _aggregation(name: str):
    if name not in AGGREGATIONS:
        raise ValueError(f"unknown GLCM aggregation {name!r}; valid: {', '.join(AGGREGATIONS)}")
    return AGGREGATIONS[name]


def glcm_features_from_counts(counts: GlcmCounts, *, aggregation: str | None = None) -> dict:
    """GLCM features of (merged) counts, aggregated as IBSI names it.

    Parameters
    ----------
    counts : GlcmCounts
        From :func:`glcm_counts` or :func:`merge_glcm_counts`.
    aggregation : {'2d-averaged', '2d-slice-merged', '2.5d-direction-merged', '2.5d-merged', \
'3d-averaged', '3d-merged'}, optional
        Default ``'2d-averaged'`` for 2-D counts, ``'3d-averaged'`` for 3-D counts; the first
        four need 2-D counts, the last two 3-D counts (see :data:`AGGREGATIONS`).

    Returns
    -------
    dict
        As :func:`glcm_features`.
    """
    if aggregation is None:
        aggregation = "2d-averaged" if counts.mode == "2d" else "3d-averaged"
    mode, code, reduce, text = _aggregation(aggregation)
    if mode != counts.mode:
        raise ValueError(
            f"GLCM aggregation {aggregation!r} needs {mode.upper()} counts, got "
            f"{counts.mode.upper()} counts; count with mode={mode!r}"
        )
    out, per_slice = reduce(counts.counts)
    out = dict(out)
    offsets = counts.offsets_zyx
    out.update(
        per_slice=per_slice,
        levels=counts.levels,
        distances=list(counts.distances),
        angles_deg=None if counts.angles_deg is None else list(counts.angles_deg),
        offsets_zyx=offsets.reshape(-1, 3).tolist(),
        mode=counts.mode,
        pairs=int(counts.counts.sum() // 2),
        symmetric=True,
        aggregation=f"{aggregation} (IBSI {code}): {text}",
        aggregation_name=aggregation,
        aggregation_ibsi=code,
        definitions=(
            "IBSI: energy = angular second moment = sum P^2; entropy in log2; offsets d * "
            "(dz, dy, dx) along lattice directions (Chebyshev distance d)"
        ),
    )
    return out


def merge_glcm_features(parts) -> dict:
    """Whole-volume features from the results of consecutive slabs, per-slice aggregations only.

    For ``'2d-averaged'`` and ``'2d-slice-merged'`` a slice's value depends on that slice alone,
    so a slab's :func:`glcm_features_from_counts` result can be kept instead of its per-slice
    counts (``Z * n_distances * n_angles * levels^2`` int64 values, 2 MB a slice and direction
    at 256 levels). The result equals the whole volume's exactly.

    Parameters
    ----------
    parts : sequence of dict
        :func:`glcm_features` or :func:`glcm_features_from_counts` results of consecutive slabs,
        in slice order, with the same aggregation, levels, distances and angles.

    Returns
    -------
    dict
        As :func:`glcm_features`.
    """
    parts = list(parts)
    if not parts:
        raise ValueError("no GLCM results to merge")
    keys = ("aggregation_name", "levels", "distances", "angles_deg")
    first = parts[0]
    for p in parts:
        if p["per_slice"] is None:
            raise ValueError(
                f"GLCM results in the {p['aggregation_name']!r} aggregation have no per-slice "
                "values; merge their counts with merge_glcm_counts instead"
            )
        if any(p[k] != first[k] for k in keys):
            raise ValueError(
                f"GLCM results to merge differ: {[first[k] for k in keys]} and "
                f"{[p[k] for k in keys]} ({', '.join(keys)})"
            )
    per = [
        {f: p["per_slice"][f][k] for f in FEATURES}
        for p in parts
        for k in range(len(p["per_slice"][FEATURES[0]]))
    ]
    means, per_slice = _slice_means(per)
    out = dict(first)
    out.update(means, per_slice=per_slice, pairs=sum(p["pairs"] for p in parts))
    return out


def glcm_matrices(image2d, *, levels: int, distances=(1,), angles=(0, 45, 90, 135), mask=None):
    """Normalised symmetric GLCMs of one 2-D image of integer grey levels (IBSI offsets).

    Parameters
    ----------
    image2d : (Y, X) int
        Grey levels in ``0 .. levels - 1``.
    levels : int
    distances : sequence of int [pixels]
        Chebyshev distances: the offset of angle ``a`` is ``d`` times its lattice direction.
    angles : sequence of float [degrees]
        0, 45, 90 or 135 (mod 180); 0 = along +x, 90 = towards row 0 (see the module docstring).
    mask : (Y, X) bool, optional
        Pixels that take part.

    Returns
    -------
    P : (levels, levels, n_distances, n_angles) float64
        Joint probabilities; all-zero where a direction has no pair inside the mask.
    """
    img = np.asarray(image2d)
    if img.ndim != 2:
        raise ValueError(f"expected a 2-D image, got shape {img.shape}")
    c = glcm_counts(img, levels=levels, distances=distances, angles=angles, mask=mask).counts[0]
    counts = np.moveaxis(c.astype(np.float64), (0, 1), (2, 3))
    total = counts.sum(axis=(0, 1), keepdims=True)
    return np.divide(counts, total, out=np.zeros_like(counts), where=total > 0)


def glcm_features(
    image,
    *,
    levels: int,
    distances=(1,),
    angles=None,
    mask=None,
    aggregation: str = "2d-averaged",
) -> dict:
    """GLCM features of a volume (or one image), aggregated as IBSI names it.

    Parameters
    ----------
    image : (Z, Y, X) or (Y, X) int
        Grey levels in ``0 .. levels - 1`` (see :func:`scaffold.imaging.profiles.quantize`).
    levels : int
        Number of grey levels (>= 2).
    distances : sequence of int [pixels]
        Chebyshev distances (IBSI offsets ``d * direction``).
    angles : sequence of float [degrees], optional
        2-D aggregations only: a subset of 0, 45, 90, 135 (mod 180), default all four; other
        angles raise ValueError. Leave None for the 3-D aggregations (13 directions).
    mask : bool array like ``image``, optional
    aggregation : {'2d-averaged', '2d-slice-merged', '2.5d-direction-merged', '2.5d-merged', \
'3d-averaged', '3d-merged'}
        See :data:`AGGREGATIONS`. The default, ``'2d-averaged'`` (IBSI BTW3), is the mean over
        directions and distances per slice, then the mean over slices.

    Returns
    -------
    dict
        ``{feature: value}`` for each of :data:`FEATURES`, plus ``per_slice`` (``{feature:
        [value or NaN per slice]}`` for the ``'2d-averaged'`` and ``'2d-slice-merged'``
        aggregations, else None), ``levels``, ``distances``, ``angles_deg`` (the angles used,
        normalised to 0..135; None in 3-D), ``offsets_zyx`` (one ``[dz, dy, dx]`` per matrix,
        distances outer), ``mode``, ``pairs`` (voxel pairs counted), ``symmetric``,
        ``aggregation`` (name, IBSI code and meaning), ``aggregation_name``,
        ``aggregation_ibsi``, ``definitions``. Slices without any pair inside the mask give NaN
        and are left out of the means; correlation is NaN on a matrix with one grey level.
    """
    mode = _aggregation(aggregation)[0]
    counts = glcm_counts(
        image, levels=levels, distances=distances, angles=angles, mask=mask, mode=mode
    )
    return glcm_features_from_counts(counts, aggregation=aggregation)
