"""Bi-layer zigzag toolpaths clipped to slice outlines (Ahsan, Xie & Khoda), as plain data.

Each layer lays parallel strands across its outline. Layers alternate between two *walk
directions* at an angle ``theta`` to each other: on a walk direction ``phi`` the strand positions
``v`` are measured along ``n = (cos phi, sin phi)`` and the strands run along
``d = (-sin phi, cos phi)``. With the defaults (``phi = 0`` then ``90``) even layers walk along X
(strands parallel to Y, spacings ``Lx`` from the X profile) and odd layers along Y, as in the
paper. Strand positions are given (:func:`plan_toolpath` ``offsets=``) or come from Algorithm 2
(:func:`paper_offsets`, :func:`scaffold.printer.spacing.variational_spacing`).
:func:`design_from_slices` makes three designs from image slices (fitted gaps, Algorithm 2,
uniform), scores them against the image's porosity map on the same pixels and plans one.

The strands are clipped to the outline shrunk by half a strand (so deposited material stays
inside the contour), holes included, and joined into continuous paths: the end of a strand is
linked to the start of one on the next strand by following the (shrunk) boundary, when no other
strand ends on the way and the link is short (at most ``LINK_FACTOR`` spacings). Everything else
is a travel with the valve closed. The result, :class:`Toolpath`, is layers -> paths -> points;
the valve is open along a path and closed between paths.
"""

from __future__ import annotations

import bisect
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from scaffold.printer.spacing import (
    cell_porosity,
    min_porosity,
    spacing_from_porosity,
    variational_spacing,
)

LINK_FACTOR = 3.0
"""Longest boundary link between two strands, in strand spacings."""

PorosityFn = Callable[[np.ndarray], np.ndarray]
"""``coordinate [mm] -> porosity``, vectorised over a float array."""


@dataclass(frozen=True, kw_only=True)
class DepositionPath:
    """A continuous deposition: the valve opens at the first point and closes at the last.

    Attributes
    ----------
    points : (N, 2) float64 [mm]
        ``(x, y)`` vertices at the layer's height.
    spacing_mm : (N-1,) float64 [mm]
        Strand spacing of each segment (NaN on boundary links), for colouring previews.
    """

    points: np.ndarray
    spacing_mm: np.ndarray

    @cached_property
    def length_mm(self) -> float:  # asked for by the header, the report and the volume
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


@dataclass(frozen=True, kw_only=True)
class Layer:
    """One printed layer.

    Attributes
    ----------
    index : int
    z_mm : float [mm]
        Nozzle height while depositing.
    walk_deg : float [deg]
        Walk direction ``phi``; strands run at ``phi + 90``.
    offsets_mm : (K,) float64 [mm]
        Strand positions along ``n``.
    spacings_mm : (K,) float64 [mm]
        Spacing computed at each strand (Algorithm 2).
    outline : shapely.MultiPolygon
        The slice contour (with holes) in mm.
    paths : tuple of DepositionPath
    """

    index: int
    z_mm: float
    walk_deg: float
    offsets_mm: np.ndarray
    spacings_mm: np.ndarray
    outline: object
    paths: tuple[DepositionPath, ...]


@dataclass(frozen=True, kw_only=True)
class Toolpath:
    """A deposition plan: layers -> paths -> points (valve open along each path).

    Attributes
    ----------
    layers : tuple of Layer
    diameter_mm : float [mm]
        Strand (nozzle) diameter ``D``.
    layer_height_mm : float [mm]
    theta_deg : float [deg]
        Angle between the strands of consecutive layers.
    regions : tuple of dict
        Target cell porosity per region of each bi-layer: ``layers`` (the two indices),
        ``bounds`` ``[xmin, ymin, xmax, ymax]`` mm, ``target_porosity`` (mean over the region's
        samples of eq. 4 on the target spacings), ``samples``.
    """

    layers: tuple[Layer, ...]
    diameter_mm: float
    layer_height_mm: float
    theta_deg: float
    regions: tuple[dict, ...] = field(default=(), compare=False)

    @property
    def deposited_length_mm(self) -> float:
        return float(sum(p.length_mm for layer in self.layers for p in layer.paths))

    @property
    def material_volume_mm3(self) -> float:
        """Deposited strand length times the strand cross-section ``pi D^2 / 4``."""
        return self.deposited_length_mm * math.pi * self.diameter_mm**2 / 4.0

    @property
    def path_count(self) -> int:
        return sum(len(layer.paths) for layer in self.layers)

    def bounds(self) -> tuple[float, float, float, float, float, float]:
        """``(xmin, xmax, ymin, ymax, zmin, zmax)`` of the deposition points, mm."""
        pts = [p.points for layer in self.layers for p in layer.paths]
        if not pts:
            raise ValueError("the toolpath deposits nothing (every layer is empty)")
        xy = np.concatenate(pts)
        zs = [layer.z_mm for layer in self.layers if layer.paths]
        return (
            float(xy[:, 0].min()),
            float(xy[:, 0].max()),
            float(xy[:, 1].min()),
            float(xy[:, 1].max()),
            float(min(zs)),
            float(max(zs)),
        )


def _frame(walk_deg: float) -> tuple[np.ndarray, np.ndarray]:
    a = math.radians(walk_deg)
    n = np.array([math.cos(a), math.sin(a)])
    d = np.array([-math.sin(a), math.cos(a)])
    return n, d


def clip_strands(region, *, walk_deg: float, offsets: np.ndarray, min_length: float = 0.0):
    """Strands at ``offsets`` along the walk direction, clipped to ``region``.

    Parameters
    ----------
    region : shapely Polygon or MultiPolygon [mm]
    walk_deg : float [deg]
    offsets : (K,) float [mm]
        Positions along ``n = (cos phi, sin phi)``.
    min_length : float [mm]
        Pieces shorter than this are dropped.

    Returns
    -------
    list of (k, p0, p1)
        Strand index and the piece's end points ``(2,)`` float64, ``p0`` before ``p1`` along
        ``d``, sorted by ``k`` then position along ``d``.
    """
    n, d = _frame(walk_deg)
    offsets = np.asarray(offsets, dtype=np.float64)
    if region.is_empty or offsets.size == 0:
        return []
    # every boundary edge crossing each strand's line v = c, in the (v, u) frame; an edge counts
    # for c in [min v, max v) so a vertex on the line is counted once; sorted along each line,
    # the crossings pair up into the pieces inside (even-odd rule: rings never cross)
    rings = [
        np.asarray(ring.coords, dtype=np.float64)
        for poly in getattr(region, "geoms", [region])
        if not poly.is_empty
        for ring in (poly.exterior, *poly.interiors)
    ]
    a = np.concatenate([r[:-1] for r in rings])
    b = np.concatenate([r[1:] for r in rings])
    va, vb, ua, ub = a @ n, b @ n, a @ d, b @ d
    order = np.argsort(offsets, kind="stable")
    c = offsets[order]
    lo = np.searchsorted(c, np.minimum(va, vb), side="left")
    hi = np.searchsorted(c, np.maximum(va, vb), side="left")
    count = hi - lo
    edge = np.repeat(np.arange(len(a)), count)
    line = np.repeat(lo - np.cumsum(np.r_[0, count[:-1]]), count) + np.arange(count.sum())
    cv = c[line]
    f = (cv - va[edge]) / (vb[edge] - va[edge])
    u = ua[edge] + f * (ub[edge] - ua[edge])
    srt = np.lexsort((u, line))
    line, u = line[srt], u[srt]
    if line.size % 2 or np.any(line[0::2] != line[1::2]):
        raise ValueError("the region's rings cross: cannot clip strands to it (invalid outline)")
    j, u0, u1 = line[0::2], u[0::2], u[1::2]
    keep = (u1 - u0 >= min_length) & (u1 > u0)
    j, u0, u1 = j[keep], u0[keep], u1[keep]
    base = c[j][:, None] * n
    p0 = base + u0[:, None] * d
    p1 = base + u1[:, None] * d
    k = order[j]
    # by strand, then along it: u0 is p0's position along d (what p0 . d gives, up to
    # rounding; the pieces of one strand are disjoint, so they come in the same order)
    return [(int(k[i]), p0[i], p1[i]) for i in np.lexsort((u0, k))]


class _Rings:
    """The boundary rings of a region, for following it between strand ends."""

    def __init__(self, region):
        from shapely.geometry import LineString

        self.lines = []
        for poly in getattr(region, "geoms", [region]):
            if poly.is_empty:
                continue
            for ring in (poly.exterior, *poly.interiors):
                self.lines.append(LineString(ring.coords))
        self.length = [ln.length for ln in self.lines]
        self.xy = [np.asarray(ln.coords, dtype=np.float64) for ln in self.lines]
        self.cum = [
            np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
            for xy in self.xy
        ]
        self._lists: dict[int, tuple[list, list]] = {}

    def lists(self, r: int) -> tuple[list, list]:
        """Ring ``r``'s ``cum`` and ``xy`` as Python lists (the same values), made when first
        asked for: an arc is cut per link, a few thousand per layer."""
        got = self._lists.get(r)
        if got is None:
            got = self._lists[r] = (self.cum[r].tolist(), self.xy[r].tolist())
        return got

    def locate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ring index and distance along it of each point (points on the boundary)."""
        import shapely

        # the nearest boundary edge of each point (an STRtree of the rings' edges), then the
        # distance along its ring: the edge's start plus the projection onto the edge
        starts = np.concatenate([xy[:-1] for xy in self.xy])
        stops = np.concatenate([xy[1:] for xy in self.xy])
        ring_of_edge = np.concatenate(
            [np.full(len(xy) - 1, r, dtype=np.intp) for r, xy in enumerate(self.xy)]
        )
        cum_of_edge = np.concatenate([cum[:-1] for cum in self.cum])
        tree = shapely.STRtree(shapely.linestrings(np.stack([starts, stops], axis=1)))
        found, edge = tree.query_nearest(shapely.points(points), all_matches=False)
        nearest = np.empty(len(points), dtype=np.intp)
        nearest[found] = edge
        a, b = starts[nearest], stops[nearest]
        ab = b - a
        length = np.linalg.norm(ab, axis=1)
        along = np.einsum("ij,ij->i", points - a, ab) / np.where(length > 0, length, 1.0)
        pos = cum_of_edge[nearest] + np.clip(along, 0.0, length)
        return ring_of_edge[nearest], pos

    def places(self, rings: np.ndarray, s: np.ndarray) -> tuple[list, list, list]:
        """For points at distances ``s`` along rings ``rings``, all at once: ``_at(r, s)``,
        ``bisect_right(cum, s)`` and ``bisect_left(cum, s)`` of each (Python lists; the same
        float operations, elementwise)."""
        at = np.empty((len(s), 2))
        right = np.empty(len(s), dtype=np.intp)
        left = np.empty(len(s), dtype=np.intp)
        for r in np.unique(rings).tolist():
            sel = np.flatnonzero(rings == r)
            cum, xy, v = self.cum[r], self.xy[r], s[sel]
            right[sel] = np.searchsorted(cum, v, side="right")
            left[sel] = np.searchsorted(cum, v, side="left")
            j = np.minimum(np.maximum(right[sel] - 1, 0), len(cum) - 2)
            seg = cum[j + 1] - cum[j]
            f = np.where(seg <= 0, 0.0, (v - cum[j]) / np.where(seg <= 0, 1.0, seg))
            x0, x1 = xy[j], xy[j + 1]
            at[sel] = x0 + f[:, None] * (x1 - x0)
        return at.tolist(), right.tolist(), left.tolist()

    def _at(self, r: int, s: float) -> tuple[float, float]:
        """The point at distance ``s`` along ring ``r``."""
        cum, xy = self.lists(r)
        j = min(max(bisect.bisect_right(cum, s) - 1, 0), len(cum) - 2)
        seg = cum[j + 1] - cum[j]
        f = 0.0 if seg <= 0 else (s - cum[j]) / seg
        (x0, y0), (x1, y1) = xy[j], xy[j + 1]
        return x0 + f * (x1 - x0), y0 + f * (y1 - y0)

    def _span(self, r: int, a: float, b: float) -> list:
        """Ring ``r`` from ``a`` to ``b >= a`` (no wrap): end points and the vertices between."""
        cum, xy = self.lists(r)
        i0, i1 = bisect.bisect_right(cum, a), bisect.bisect_left(cum, b)
        return [self._at(r, a), *xy[i0:i1], self._at(r, b)]

    def arc(self, r: int, s0: float, s1: float, forward: bool) -> list:
        """Points ``[x, y]`` of ring ``r`` from ``s0`` to ``s1``, going forward or backward."""
        total = self.length[r]
        if forward:
            if s1 >= s0:
                return self._span(r, s0, s1)
            return self._span(r, s0, total) + self._span(r, 0.0, s1)[1:]
        if s1 <= s0:
            return self._span(r, s1, s0)[::-1]
        return self._span(r, 0.0, s0)[::-1] + self._span(r, s1, total)[::-1][1:]


def _edge_in_discs(px, py, qx, qy, a, b, r2) -> bool:
    """Whether the edge ``p -> q`` (``p`` in disc ``a``, ``q`` in disc ``b``, radius^2 ``r2``)
    lies in the two discs: the part in ``a`` runs from ``p`` to the far root, the part in ``b``
    from the near root to ``q``; they must meet."""
    dx, dy = qx - px, qy - py
    dd = dx * dx + dy * dy
    if dd <= 0:
        return True
    roots = []
    for cx, cy in (a, b):
        ox, oy = px - cx, py - cy
        half_b = ox * dx + oy * dy
        disc = half_b * half_b - dd * (ox * ox + oy * oy - r2)
        if disc < 0:
            return False
        roots.append((-half_b, math.sqrt(disc)))
    far_a = (roots[0][0] + roots[0][1]) / dd
    near_b = (roots[1][0] - roots[1][1]) / dd
    return near_b <= far_a


def join_strands(
    region,
    strands,
    spacings: np.ndarray,
    *,
    link_factor: float = LINK_FACTOR,
    clearance: float = 0.0,
):
    """Continuous zigzag paths from clipped strands, linked along the region's boundary.

    Parameters
    ----------
    region : shapely Polygon or MultiPolygon [mm]
        The region the strands were clipped to (their ends lie on its boundary).
    strands : list of (k, p0, p1)
        From :func:`clip_strands`.
    spacings : (K,) float [mm]
        Spacing of each strand index (sets the longest link and the colouring).
    link_factor : float
        Longest link, in spacings.
    clearance : float [mm]
        A link must keep this far (the strand diameter) from every strand, apart from within
        ``2 clearance`` of its two ends (where it meets its strands at 30 degrees or more);
        otherwise it would overlap one (a boundary running along a strand) and the head travels
        instead.

    Returns
    -------
    list of DepositionPath
    """
    if not strands:
        return []
    import shapely

    spacings = np.asarray(spacings, dtype=np.float64)
    rings = _Rings(region)
    n_strands = len(strands)
    ends = np.empty((n_strands, 2, 2))  # end 2i = strand i's p0, 2i + 1 its p1
    for i, (_, p0, p1) in enumerate(strands):
        ends[i, 0], ends[i, 1] = p0, p1
    tree = shapely.STRtree(shapely.linestrings(ends))
    ends = ends.reshape(-1, 2)
    ring_of, pos_of = rings.locate(ends)
    strand_k = np.fromiter((s[0] for s in strands), dtype=np.intp, count=n_strands)
    # each end's two neighbours along its ring (the only ends a link from it can reach), in
    # arrays for all ends at once: the end just after it (a forward link) and just before it
    after = np.empty(len(ends), dtype=np.intp)
    before = np.empty(len(ends), dtype=np.intp)
    for r in np.unique(ring_of):
        idx = np.flatnonzero(ring_of == r)
        order = idx[np.argsort(pos_of[idx])]
        after[order] = np.roll(order, -1)
        before[order] = np.roll(order, 1)
    # a link's length along the ring and the longest it may be (the same float operations as
    # one link at a time); a neighbour is a candidate if it lies on strand index k + 1
    total = np.asarray(rings.length, dtype=np.float64)[ring_of]
    k_end = np.repeat(strand_k, 2)
    limit = link_factor * spacings[np.minimum(k_end, len(spacings) - 1)]
    gap_after = np.remainder(pos_of[after] - pos_of, total)
    gap_before = total - np.remainder(pos_of[before] - pos_of, total)
    # (not longer than the limit, written as the walk compares them: a NaN is no bar)
    self_ = np.arange(len(ends))
    ok_after = (k_end[after] == k_end + 1) & (after != self_) & ~(gap_after > limit)
    ok_before = (k_end[before] == k_end + 1) & (before != self_) & ~(gap_before > limit)
    # where each end lies on its ring, for the arcs: its point (``_Rings._at``) and the ring
    # vertices after and before it (``bisect_right`` / ``bisect_left`` of its distance), the
    # same values as cutting each arc afresh
    at_xy, v_after, v_before = rings.places(ring_of, pos_of)
    # the per-end values the walk reads one at a time, as Python lists (the same floats)
    ring_list, pos_list = ring_of.tolist(), pos_of.tolist()
    after_list, before_list = after.tolist(), before.tolist()
    ok_after_list, ok_before_list = ok_after.tolist(), ok_before.tolist()
    gap_after_list, gap_before_list = gap_after.tolist(), gap_before.tolist()
    k_list, spacing_list = strand_k.tolist(), spacings.tolist()
    used_list = [False] * n_strands
    end_list = ends.tolist()
    discs: dict[int, object] = {}  # the 2 D disc around a strand end, buffered when needed
    inside = 0.0
    if clearance > 0:
        first = shapely.buffer(shapely.points(ends[0]), 2 * clearance)
        # a radius every disc (the same polygon about its centre) surely contains: its
        # inscribed circle, less rounding
        inside = shapely.distance(first.exterior, shapely.points(ends[0])) * (1 - 1e-9)

    def disc(e: int):
        if e not in discs:
            discs[e] = shapely.buffer(shapely.points(ends[e]), 2 * clearance)
        return discs[e]

    def clear(arc: list, e: int, f: int) -> bool:
        if clearance <= 0 or len(arc) < 2:
            return True
        # most links lie inside their two end discs (nothing is left to clear): each edge with
        # both points well inside one disc is inside it (a disc is convex)
        (ex, ey), (fx, fy) = end_list[e], end_list[f]
        r2 = inside * inside
        was = None
        for x, y in arc:
            in_e = (x - ex) * (x - ex) + (y - ey) * (y - ey) <= r2
            in_f = (x - fx) * (x - fx) + (y - fy) * (y - fy) <= r2
            if was is not None:
                px, py, was_e, was_f = was
                if not ((was_e and in_e) or (was_f and in_f)):
                    # from one disc into the other: inside both while the part of the edge in
                    # the first disc reaches the part in the second
                    if was_e and in_f:
                        reach = _edge_in_discs(px, py, x, y, (ex, ey), (fx, fy), r2)
                    elif was_f and in_e:
                        reach = _edge_in_discs(px, py, x, y, (fx, fy), (ex, ey), r2)
                    else:
                        reach = False
                    if not reach:
                        break
            was = (x, y, in_e, in_f)
        else:
            return True
        # near its two ends a link meets its strands; allowed down to 30 degrees (2 D discs)
        rest = shapely.difference(shapely.difference(shapely.linestrings(arc), disc(e)), disc(f))
        if rest.is_empty:
            return True
        hits = tree.query(rest, predicate="dwithin", distance=clearance * (1 - 1e-3))
        return len(hits) == 0

    def link(e: int):
        """The best (next end, arc points) from end ``e`` to an unused strand on k + 1."""
        f, forward = -1, True
        if ok_after_list[e] and not used_list[after_list[e] // 2]:
            f = after_list[e]
        g = before_list[e]
        if ok_before_list[e] and not used_list[g // 2]:
            if f < 0 or not gap_before_list[e] >= gap_after_list[e]:
                f, forward = g, False
        if f < 0:
            return None
        r, s0, s1 = ring_list[e], pos_list[e], pos_list[f]
        if forward and s1 >= s0:  # rings.arc(r, s0, s1, forward) without a wrap past 0
            arc = [at_xy[e], *rings.lists(r)[1][v_after[e] : v_before[f]], at_xy[f]]
        elif not forward and s1 <= s0:
            arc = [at_xy[f], *rings.lists(r)[1][v_after[f] : v_before[e]], at_xy[e]][::-1]
        else:
            arc = rings.arc(r, s0, s1, forward)
        return (f, arc) if clear(arc, e, f) else None

    # the next path starts at the free end nearest the last path's end, on the lowest strand
    # index left: ends by strand index, the used ones skipped
    by_k: dict[int, list[int]] = {}
    for i, k in enumerate(k_list):
        by_k.setdefault(k, []).append(i)
    levels = sorted(by_k)
    level = 0
    paths = []
    here = end_list[0]
    left = n_strands
    while left:
        while all(used_list[i] for i in by_k[levels[level]]):
            level += 1
        cand = [i for i in by_k[levels[level]] if not used_list[i]]
        cand_ends = [2 * i for i in cand] + [2 * i + 1 for i in cand]
        hx, hy = here
        dist = []
        for c in cand_ends:  # np.linalg.norm's float operations, one end at a time
            dx, dy = end_list[c][0] - hx, end_list[c][1] - hy
            dist.append(math.sqrt(dx * dx + dy * dy))
        start = cand_ends[dist.index(min(dist))]
        pts, spc = [end_list[start]], []
        e = start
        while True:
            i = e // 2
            used_list[i] = True
            left -= 1
            other = e ^ 1
            pts.append(end_list[other])
            spc.append(spacing_list[k_list[i]])
            nxt = link(other)
            if nxt is None:
                break
            f, arc = nxt
            arc = arc[1:] if len(arc) > 1 else arc
            arc[-1] = end_list[f]
            pts.extend(arc)
            spc.extend([math.nan] * len(arc))
            e = f
        here = pts[-1]
        points = np.asarray(pts, dtype=np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
        seg_spc = np.asarray(spc, dtype=np.float64)[keep[1:]]
        paths.append(DepositionPath(points=points[keep], spacing_mm=seg_spc))
    return paths


def walk_porosity(walk_deg: float, porosity_x: PorosityFn, porosity_y: PorosityFn, centre):
    """Porosity along a walk direction from the X and Y porosity profiles.

    On a walk at ``phi`` through ``centre``, the point at position ``v`` (along ``n``) is
    ``q = centre + (v - centre . n) n`` and its porosity is
    ``cos^2(phi) porosity_x(q_x) + sin^2(phi) porosity_y(q_y)``: the X profile at 0 degrees,
    the Y profile at 90 degrees.
    """
    n, _ = _frame(walk_deg)
    c = np.asarray(centre, dtype=np.float64)
    wx, wy = n[0] ** 2, n[1] ** 2
    cn = c @ n

    def porosity_at(v):
        q = c + (np.asarray(v, dtype=np.float64)[..., None] - cn) * n
        out = 0.0
        if wx > 1e-12:
            out = out + wx * np.asarray(porosity_x(q[..., 0]), dtype=np.float64)
        if wy > 1e-12:
            out = out + wy * np.asarray(porosity_y(q[..., 1]), dtype=np.float64)
        return out

    return porosity_at


def _walk_scalar(walk_deg: float, porosity_x, porosity_y, centre) -> Callable[[float], float]:
    """``float(walk_porosity(...)(np.asarray([v]))[0])`` in Python floats, for profiles with a
    ``scalar`` method (the same operations in the same order, so the same float)."""
    n, _ = _frame(walk_deg)
    c = np.asarray(centre, dtype=np.float64)
    wx, wy = float(n[0] ** 2), float(n[1] ** 2)
    cn = float(c @ n)
    (cx, cy), (nx, ny) = c.tolist(), n.tolist()
    fx, fy = porosity_x.scalar, porosity_y.scalar

    def porosity_at(v: float) -> float:
        s = v - cn
        out = 0.0
        if wx > 1e-12:
            out = out + wx * fx(cx + s * nx)
        if wy > 1e-12:
            out = out + wy * fy(cy + s * ny)
        return out

    return porosity_at


def layer_span(outline, *, walk_deg: float, diameter: float):
    """The region strands are clipped to (the outline shrunk by half a strand) and its extent.

    Returns
    -------
    region : shapely.MultiPolygon [mm]
        Empty when the outline is thinner than a strand.
    vmin, vmax : float [mm]
        Extent of ``region`` along the walk direction ``n`` (NaN when empty).
    """
    from shapely.geometry import MultiPolygon

    n, _ = _frame(walk_deg)
    region = outline.buffer(-diameter / 2.0) if not outline.is_empty else outline
    if region.is_empty:
        return MultiPolygon(), math.nan, math.nan
    if region.geom_type == "Polygon":
        region = MultiPolygon([region])
    elif region.geom_type != "MultiPolygon":
        region = MultiPolygon([g for g in region.geoms if g.geom_type == "Polygon"])
    coords = np.concatenate([np.asarray(p.exterior.coords) for p in region.geoms])
    v = coords @ n
    return region, float(v.min()), float(v.max())


def paper_offsets(
    outline,
    *,
    walk_deg: float,
    porosity_x: PorosityFn,
    porosity_y: PorosityFn,
    diameter: float,
    theta: float = 90.0,
    on_overlap: str = "clamp",
    span: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 2 across a layer: strand positions and spacings from the porosity profiles.

    The first strand lies half a spacing in from the edge of the shrunk outline (so it is not
    tangent to it), then :func:`~scaffold.printer.spacing.variational_spacing` walks on.

    Parameters
    ----------
    outline : shapely Polygon or MultiPolygon [mm]
    walk_deg : float [deg]
    porosity_x, porosity_y : callable
        Target porosity along X and along Y (see :func:`walk_porosity`).
    diameter : float [mm]
    theta : float [deg]
    on_overlap : {'raise', 'clamp'}
    span : (vmin, vmax), optional
        The shrunk outline's extent along the walk (from :func:`layer_span`).

    Returns
    -------
    offsets, spacings : (K,) float64 [mm]
    """
    if span is None:
        _, vmin, vmax = layer_span(outline, walk_deg=walk_deg, diameter=diameter)
    else:
        vmin, vmax = span
    if not math.isfinite(vmin):
        return np.zeros(0), np.zeros(0)
    centre = np.asarray(outline.centroid.coords[0])
    porosity_at = walk_porosity(walk_deg, porosity_x, porosity_y, centre)

    def scalar(x):
        return float(porosity_at(np.asarray([x]))[0])

    if all(isinstance(f, _ProfilePorosity) for f in (porosity_x, porosity_y)):
        scalar = _walk_scalar(walk_deg, porosity_x, porosity_y, centre)

    p0 = max(scalar(vmin), min_porosity(theta=theta))
    first = vmin + 0.5 * spacing_from_porosity(p0, diameter=diameter, theta=theta)
    first = min(first, 0.5 * (vmin + vmax))
    return variational_spacing(
        scalar, start=first, stop=vmax, diameter=diameter, theta=theta, on_overlap=on_overlap
    )


def plan_layer(
    outline,
    *,
    index: int,
    z_mm: float,
    walk_deg: float,
    porosity_x: PorosityFn | None = None,
    porosity_y: PorosityFn | None = None,
    diameter: float,
    theta: float = 90.0,
    on_overlap: str = "clamp",
    offsets: tuple[np.ndarray, np.ndarray] | None = None,
) -> Layer:
    """One layer: strands across the outline (Algorithm 2, or given), clipped and joined.

    Parameters
    ----------
    outline : shapely Polygon or MultiPolygon [mm]
    index : int
    z_mm : float [mm]
    walk_deg : float [deg]
    porosity_x, porosity_y : callable, optional
        Target porosity along X (``x [mm] -> p``) and along Y (``y [mm] -> p``), for
        Algorithm 2 (:func:`paper_offsets`); not needed when ``offsets`` is given.
    diameter : float [mm]
    theta : float [deg]
    on_overlap : {'raise', 'clamp'}
    offsets : ((K,) float, (K,) float) [mm], optional
        Strand positions along the walk direction and the spacing at each (e.g. from
        :func:`~scaffold.printer.spacing.strands_from_density`).

    Returns
    -------
    Layer
    """
    region, vmin, vmax = layer_span(outline, walk_deg=walk_deg, diameter=diameter)
    if region.is_empty:
        return Layer(
            index=index,
            z_mm=z_mm,
            walk_deg=walk_deg,
            offsets_mm=np.zeros(0),
            spacings_mm=np.zeros(0),
            outline=outline,
            paths=(),
        )
    if offsets is None:
        if porosity_x is None or porosity_y is None:
            raise ValueError("a layer needs strand offsets or the porosity profiles to walk")
        offsets, spacings = paper_offsets(
            outline,
            walk_deg=walk_deg,
            porosity_x=porosity_x,
            porosity_y=porosity_y,
            diameter=diameter,
            theta=theta,
            on_overlap=on_overlap,
            span=(vmin, vmax),
        )
    else:
        offsets, spacings = (np.asarray(v, dtype=np.float64) for v in offsets)
        if offsets.shape != spacings.shape or offsets.ndim != 1:
            raise ValueError(
                f"strand offsets {offsets.shape} and spacings {spacings.shape} must be two "
                "equal 1-D arrays"
            )
        if offsets.size > 1 and np.any(np.diff(offsets) < diameter * (1 - 1e-9)):
            raise ValueError(
                f"strands closer than the diameter {diameter:g} mm would overlap "
                f"(smallest gap {float(np.diff(offsets).min()):g} mm)"
            )
    strands = clip_strands(region, walk_deg=walk_deg, offsets=offsets, min_length=diameter)
    paths = join_strands(region, strands, spacings, clearance=diameter)
    return Layer(
        index=index,
        z_mm=z_mm,
        walk_deg=walk_deg,
        offsets_mm=offsets,
        spacings_mm=spacings,
        outline=outline,
        paths=tuple(paths),
    )


def outline_to_rings(outline) -> list[dict]:
    """An outline as plain lists: ``[{'exterior': [[x, y], ...], 'holes': [[[x, y], ...]]}]``."""
    polys = getattr(outline, "geoms", [outline])
    return [
        {
            "exterior": np.asarray(p.exterior.coords).round(6).tolist(),
            "holes": [np.asarray(h.coords).round(6).tolist() for h in p.interiors],
        }
        for p in polys
        if not p.is_empty
    ]


def outline_from_rings(rings: list[dict]):
    """The inverse of :func:`outline_to_rings`: a shapely MultiPolygon."""
    from shapely.geometry import MultiPolygon, Polygon

    return MultiPolygon([Polygon(r["exterior"], r.get("holes", [])) for r in rings])


def region_samples(outline, bounds, step: float) -> np.ndarray:
    """Points on a grid of pitch ``step`` inside ``bounds`` and inside ``outline``.

    Parameters
    ----------
    outline : shapely geometry [mm]
    bounds : (4,) float [mm]
        ``(xmin, ymin, xmax, ymax)``.
    step : float [mm]

    Returns
    -------
    (M, 2) float64 [mm]
    """
    import shapely

    xmin, ymin, xmax, ymax = (float(b) for b in bounds)
    nx = max(1, int(round((xmax - xmin) / step)))
    ny = max(1, int(round((ymax - ymin) / step)))
    xs = xmin + (np.arange(nx) + 0.5) * (xmax - xmin) / nx
    ys = ymin + (np.arange(ny) + 0.5) * (ymax - ymin) / ny
    gx, gy = np.meshgrid(xs, ys)
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    return pts[shapely.contains_xy(outline, pts[:, 0], pts[:, 1])]


def target_cell_porosity(points, walks, porosities, centres, *, diameter, theta):
    """Eq. 4 on the target spacings (eq. 3 of each layer's target porosity) at ``points``.

    Parameters
    ----------
    points : (M, 2) float [mm]
    walks : (2,) float [deg]
        Walk directions of the bi-layer's two layers.
    porosities : two (porosity_x, porosity_y)
        Each layer's target porosity functions.
    centres : two (2,) float [mm]
        Each layer's outline centroid (see :func:`walk_porosity`).
    diameter : float [mm]
    theta : float [deg]

    Returns
    -------
    (M,) float64
    """
    lo = min_porosity(theta=theta)
    spacing = []
    for walk, (px, py), c in zip(walks, porosities, centres, strict=True):
        n, _ = _frame(walk)
        p = np.clip(walk_porosity(walk, px, py, c)(points @ n), lo, 1 - 1e-6)
        spacing.append(spacing_from_porosity(p, diameter=diameter, theta=theta))
    return cell_porosity(spacing[0], spacing[1], diameter=diameter, theta=theta)


def bilayer_regions(layers, porosity, *, diameter, theta, grid: int = 4) -> tuple[dict, ...]:
    """Target porosity on a ``grid`` x ``grid`` split of each bi-layer (layers 0+1, 2+3, ...).

    ``target_porosity`` is eq. 4 on the planned strand spacings (what the G-code must
    reproduce); with the porosity functions given (``porosity`` not None: Algorithm 2's
    design), ``target_continuous`` is eq. 4 on eq. 3 of the target porosity at each sample
    point (the two differ by Algorithm 2's step-wise spacing).
    """
    out = []
    for a in range(0, len(layers) - 1, 2):
        la, lb = layers[a], layers[a + 1]
        if not la.paths or not lb.paths:
            continue
        outline = la.outline.intersection(lb.outline)
        if outline.is_empty:
            continue
        xmin, ymin, xmax, ymax = outline.bounds
        cx = np.linspace(xmin, xmax, grid + 1)
        cy = np.linspace(ymin, ymax, grid + 1)
        centres = [np.asarray(layer.outline.centroid.coords[0]) for layer in (la, lb)]
        inset = outline.buffer(-diameter / 2.0)
        for j in range(grid):
            for i in range(grid):
                bounds = [float(cx[i]), float(cy[j]), float(cx[i + 1]), float(cy[j + 1])]
                pts = region_samples(inset, bounds, diameter)
                for layer in (la, lb):  # only where strands lie on both sides
                    v = pts @ _frame(layer.walk_deg)[0]
                    pts = pts[(v > layer.offsets_mm[0]) & (v < layer.offsets_mm[-1])]
                if len(pts) < 10:
                    continue
                # the design's intent: eq. 4 on the planned spacings (Algorithm 2 holds each
                # spacing from the porosity where it starts); the image-continuous target is
                # ``target_cell_porosity`` (reported as ``target_continuous``)
                sa = local_spacing(la.offsets_mm, pts @ _frame(la.walk_deg)[0])
                sb = local_spacing(lb.offsets_mm, pts @ _frame(lb.walk_deg)[0])
                target = cell_porosity(sa, sb, diameter=diameter, theta=theta)
                entry = {
                    "layers": [a, a + 1],
                    "bounds": bounds,
                    "target_porosity": float(np.mean(target)),
                    "samples": len(pts),
                }
                if porosity is not None:
                    continuous = target_cell_porosity(
                        pts,
                        (la.walk_deg, lb.walk_deg),
                        (porosity[a], porosity[a + 1]),
                        centres,
                        diameter=diameter,
                        theta=theta,
                    )
                    entry["target_continuous"] = float(np.mean(continuous))
                out.append(entry)
    return tuple(out)


def plan_toolpath(
    outlines: Sequence,
    porosity: Sequence[tuple[PorosityFn, PorosityFn]] | None = None,
    *,
    offsets: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    diameter: float,
    layer_height: float | None = None,
    theta: float = 90.0,
    first_walk_deg: float = 0.0,
    z0: float = 0.0,
    on_overlap: str = "clamp",
    progress: Callable[[int], None] | None = None,
) -> Toolpath:
    """Bi-layer zigzag toolpath over a stack of outlines.

    Parameters
    ----------
    outlines : sequence of shapely (Multi)Polygon [mm]
        One per layer, bottom first.
    porosity : sequence of (porosity_x, porosity_y), optional
        Target porosity functions per layer, for Algorithm 2 (see :func:`plan_layer`).
    offsets : sequence of (offsets, spacings), optional
        Instead of ``porosity``: each layer's strand positions and spacings [mm].
    diameter : float [mm]
        Strand diameter ``D``.
    layer_height : float [mm], optional
        Default ``D`` (the paper's bi-layer cell is ``2 D`` high).
    theta : float [deg]
        Angle between consecutive layers' strands; layers alternate walking at
        ``first_walk_deg`` and ``first_walk_deg + theta``.
    first_walk_deg : float [deg]
    z0 : float [mm]
        Bed height; layer ``i`` is deposited at ``z0 + (i + 1) * layer_height``.
    on_overlap : {'raise', 'clamp'}
    progress : callable, optional
        Called with each finished layer index.

    Returns
    -------
    Toolpath
    """
    if (porosity is None) == (offsets is None):
        raise ValueError("give either the porosity profiles or the strand offsets of each layer")
    per_layer = porosity if porosity is not None else offsets
    what = "porosity profiles" if porosity is not None else "strand offsets"
    if len(outlines) != len(per_layer):
        raise ValueError(
            f"{len(outlines)} outlines but {len(per_layer)} {what}; one of each per layer"
        )
    if not outlines:
        raise ValueError("no layers to plan (give at least one slice)")
    d = float(diameter)
    if not (math.isfinite(d) and d > 0):
        raise ValueError(f"nozzle diameter must be a positive number of mm, got {diameter!r}")
    h = d if layer_height is None else float(layer_height)
    if not (math.isfinite(h) and 0 < h <= 2 * d):
        raise ValueError(
            f"layer height {h:g} mm must be positive and at most twice the strand diameter "
            f"({2 * d:g} mm)"
        )
    layers = []
    for i, outline in enumerate(outlines):
        px, py = porosity[i] if porosity is not None else (None, None)
        layers.append(
            plan_layer(
                outline,
                index=i,
                z_mm=z0 + (i + 1) * h,
                walk_deg=first_walk_deg + (theta if i % 2 else 0.0),
                porosity_x=px,
                porosity_y=py,
                diameter=d,
                theta=theta,
                on_overlap=on_overlap,
                offsets=None if offsets is None else offsets[i],
            )
        )
        if progress is not None:
            progress(i)
    regions = bilayer_regions(layers, porosity, diameter=d, theta=theta)
    return Toolpath(
        layers=tuple(layers),
        diameter_mm=d,
        layer_height_mm=h,
        theta_deg=float(theta),
        regions=regions,
    )


def local_spacing(offsets: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Spacing between the strands either side of each position ``v`` (NaN outside them).

    Parameters
    ----------
    offsets : (K,) float [mm]
        Sorted strand positions along a walk direction.
    v : (M,) float [mm]
        Positions along the same direction.
    """
    v = np.asarray(v, dtype=np.float64)
    out = np.full(v.shape, np.nan)
    if len(offsets) < 2:
        return out
    j = np.searchsorted(offsets, v)
    ok = (j > 0) & (j < len(offsets))
    out[ok] = offsets[j[ok]] - offsets[j[ok] - 1]
    return out


PROFILE_SCOPES = ("part", "image")
"""Mean profiles over the part's pixels of each column/row, or over the whole image (paper)."""

SPACING_METHODS = ("fit", "paper", "uniform")
"""Strand gaps fitted to the image's porosity map (eq. 4), Algorithm 2 as published, or constant."""

PORE_CAP = 0.95
"""Largest porosity the fitted grey mapping gives, and the default largest gap's porosity."""

MIN_COMPARED_POROSITY = 0.05
"""Pixels of the image less porous than this are left out of the relative error."""


@dataclass(frozen=True, kw_only=True)
class SliceDesign:
    """A toolpath designed from image slices, with what it was compared against.

    Attributes
    ----------
    toolpath : Toolpath
        The printed design (``spacing``'s strands).
    spacing : {'fit', 'paper', 'uniform'}
    mapping : callable
        The profile value -> porosity mapping used by Algorithm 2 (fitted or given).
    mapping_bounds : tuple of str
        Which bounds the fitted grey mapping rests on (empty: none, or a given mapping).
    fits : list of (BezierFit, BezierFit)
        The X and Y profile fits of each layer's slice.
    design_maps, image_maps : (P, ny, nx) float32
        Per bi-layer ``P``: porosity of the printed design (eq. 4 on the strand gaps) and of
        the image (the mean of the bi-layer's two slices' maps), on the slice's pixel grid; NaN
        outside the part.
    comparison_maps : dict of str -> (ny, nx) float32
        The first bi-layer's design map for each of 'fit', 'paper' and 'uniform'.
    porosity_error_proposed : float [%]
        The printed design's error: mean of ``|p_design - p_image| / p_image`` over the part's
        pixels (where ``p_image >= 0.05``).
    porosity_error_fit, porosity_error_paper, porosity_error_uniform : float [%]
        The same for the fitted, Algorithm 2 and constant designs, on the same pixels.
    fit_choice : tuple of str
        Per bi-layer, which candidate the fit kept ('fit from uniform', 'fit from paper',
        'paper' or 'uniform': the one with the least error).
    uniform_porosity : float
        The constant design's porosity (the image's mean, within the reachable range).
    compared_pixels : int
    max_gap_mm : float [mm]
    max_gap_change_mm : float or None [mm]
    compare_cells : dict or None
        Table 1 of the paper: mean % error of K random cells per design (see
        :func:`design_from_slices`).
    """

    toolpath: Toolpath
    spacing: str
    mapping: object
    mapping_bounds: tuple[str, ...]
    fits: list
    design_maps: np.ndarray
    image_maps: np.ndarray
    comparison_maps: dict
    porosity_error_proposed: float
    porosity_error_fit: float
    porosity_error_paper: float
    porosity_error_uniform: float
    fit_choice: tuple[str, ...]
    uniform_porosity: float
    compared_pixels: int
    max_gap_mm: float
    max_gap_change_mm: float | None
    compare_cells: dict | None = None


def _profile(values: np.ndarray, region: np.ndarray, axis: int, scope: str) -> np.ndarray:
    """Mean of ``values`` along ``axis`` (over ``region`` for 'part'); gaps from the nearest."""
    return _profiles(values, region, scope)[axis]


def _profiles(values: np.ndarray, region: np.ndarray, scope: str) -> tuple[np.ndarray, ...]:
    """:func:`_profile` along axis 0 and along axis 1, the masked slice made once."""
    from scaffold.imaging.profiles import mean_profiles

    if scope == "image":
        return mean_profiles(np.nan_to_num(values))
    w = region.astype(np.float64)
    masked = np.where(region, np.nan_to_num(values), 0.0)
    out = []
    for axis in (0, 1):
        num = masked.sum(axis=axis)
        den = w.sum(axis=axis)
        prof = np.full(num.shape, np.nan)
        ok = den > 0
        prof[ok] = num[ok] / den[ok]
        if not ok.any():
            raise ValueError("the slice's part region is empty: nothing to take a profile of")
        idx = np.arange(prof.size)
        out.append(np.interp(idx, idx[ok], prof[ok]))
    return tuple(out)


def _fit_profiles(profiles: Sequence[np.ndarray], *, initial_points: int, mse_threshold: float):
    """:func:`scaffold.imaging.profiles.fit_bezier` of each profile, the same fits, in lockstep.

    Algorithm 1 grows each profile's segments one candidate at a time; here every profile's
    next candidate is scored in one batch per degree (eq. 2: the cached node matrix of its
    degree times its points, the mean squared distance), then each profile decides as
    ``fit_bezier`` does. The batch sums in another order, so an error within a millionth of
    the threshold is computed again exactly as ``fit_bezier`` computes it (no decision can
    differ by rounding), and so is the error kept with each segment (the same floats).
    Profiles ``fit_bezier`` would refuse, or of one sample, are passed to it.

    Returns
    -------
    list of BezierFit
    """
    from scaffold.imaging.profiles import BezierFit, BezierSegment, _bernstein_nodes, fit_bezier

    s, e = int(initial_points), float(mse_threshold)
    profs = [np.asarray(p, dtype=np.float64) for p in profiles]
    out: list = [None] * len(profs)
    batch = []
    for j, p in enumerate(profs):
        usual = s >= 2 and math.isfinite(e) and e > 0 and p.ndim == 1 and p.size >= 2
        if usual and np.isfinite(p).all():
            batch.append(j)
        else:  # its errors, or its one segment
            out[j] = fit_bezier(p, initial_points=initial_points, mse_threshold=mse_threshold)
    if not batch:
        return out
    width = max(profs[j].size for j in batch)
    values = np.zeros((len(batch), width))
    for row, j in enumerate(batch):
        values[row, : profs[j].size] = profs[j]

    def error(n: int, rows: np.ndarray, starts: np.ndarray) -> np.ndarray:
        at = starts[:, None] + np.arange(n + 1)
        pts = np.empty((len(rows), n + 1, 2))
        pts[:, :, 0] = at
        pts[:, :, 1] = values[rows[:, None], at]
        res = pts - _bernstein_nodes(n) @ pts
        res *= res
        return res.sum(axis=(1, 2)) / (n + 1)

    def exact(row: int, start: int, stop: int) -> float:
        pts = np.column_stack(
            [np.arange(start, stop + 1, dtype=np.float64), values[row, start : stop + 1]]
        )
        curve = _bernstein_nodes(stop - start) @ pts
        return float(np.mean(np.sum((pts - curve) ** 2, axis=1)))

    last = [profs[j].size - 1 for j in batch]
    segments: list[list] = [[] for _ in batch]
    # per profile: (start, accepted stop or -1, candidate stop)
    state = {row: (0, -1, min(s - 1, last[row])) for row in range(len(batch))}
    while state:
        rows = np.fromiter(state, dtype=np.intp, count=len(state))
        starts = np.array([state[r][0] for r in rows], dtype=np.intp)
        degree = np.array([state[r][2] for r in rows], dtype=np.intp) - starts
        mse = np.empty(len(rows))
        for n in np.unique(degree).tolist():
            sel = degree == n
            mse[sel] = error(n, rows[sel], starts[sel])
        for r, start, m in zip(rows.tolist(), starts.tolist(), mse.tolist(), strict=True):
            _, stop, cand = state[r]
            if abs(m - e) <= 1e-6 * e:
                m = exact(r, start, cand)
            if stop < 0 or m < e:  # the first candidate is taken; a grown one while below E_thr
                stop = cand
                if m < e and stop < last[r]:
                    state[r] = (start, stop, min(stop + s - 1, last[r]))
                    continue
            pts = np.column_stack(
                [np.arange(start, stop + 1, dtype=np.float64), values[r, start : stop + 1]]
            )
            segments[r].append(
                BezierSegment(start=start, stop=stop, control_points=pts, mse=exact(r, start, stop))
            )
            if stop < last[r]:
                state[r] = (stop, -1, min(stop + s - 1, last[r]))
            else:
                del state[r]
    for row, j in enumerate(batch):
        out[j] = BezierFit(
            segments=segments[row], initial_points=s, mse_threshold=e, length=profs[j].size
        )
    return out


def _clip_float(x: float, lo: float, hi: float) -> float:
    """``float(np.clip(x, lo, hi))`` for a Python float (NumPy's own where ``x`` is a bound or
    NaN, so a signed zero comes out as NumPy gives it)."""
    if lo < x < hi:
        return x
    if x < lo:
        return lo
    if x > hi:
        return hi
    return float(np.clip(np.float64(x), lo, hi))


class _ProfilePorosity:
    """``coordinate [mm] -> chosen[0](fit at its sample)``, clipped to the profile's samples.

    Calling it is ``fit.evaluate``; for one position (Algorithm 2's walk asks one at a time)
    straight from its segment, which is what ``fit.evaluate`` computes there, without its
    checks. :meth:`scalar` is that one-position value for a Python float, the same float:
    the same operations, in Python floats where NumPy would work on one-element arrays.
    """

    def __init__(self, fit, origin: float, pitch: float, count: int, chosen: list):
        self.fit, self.origin, self.pitch, self.count, self.chosen = (
            fit, origin, pitch, count, chosen,
        )  # fmt: skip
        self.stops = [g.stop for g in fit.segments]

    def __call__(self, v):
        t = np.clip((np.asarray(v, dtype=np.float64) - self.origin) / self.pitch, 0, self.count - 1)
        if t.size == 1 and math.isfinite(float(t.flat[0])):
            k = min(bisect.bisect_left(self.stops, float(t.flat[0])), len(self.stops) - 1)
            return self.chosen[0](self.fit.segments[k].evaluate(t))
        return self.chosen[0](self.fit.evaluate(t))

    def scalar(self, v: float) -> float:
        """``float(self(np.asarray([v]))[0])``."""
        from scaffold.imaging.profiles import _bernstein
        from scaffold.printer.spacing import GreyToPorosity

        t = (v - self.origin) / self.pitch
        if not math.isfinite(t):
            return float(np.asarray(self(np.asarray([v])))[0])
        t = _clip_float(t, 0.0, float(self.count - 1))
        seg = self.fit.segments[min(bisect.bisect_left(self.stops, t), len(self.stops) - 1)]
        if seg.degree == 0:
            grey = np.full(1, seg.control_points[0, 1])
        else:
            u = _clip_float((t - seg.start) / seg.degree, 0.0, 1.0)
            grey = _bernstein(seg.degree, np.array([u])) @ seg.control_points[:, 1]
        mapping = self.chosen[0]
        if type(mapping) is GreyToPorosity:
            return mapping.scalar(float(grey[0]))
        return float(np.asarray(mapping(grey))[0])


def _profile_porosity(fit, origin: float, pitch: float, count: int, chosen: list) -> PorosityFn:
    """``coordinate [mm] -> chosen[0](fit at its sample)`` (see :class:`_ProfilePorosity`)."""
    return _ProfilePorosity(fit, origin, pitch, count, chosen)


def _line_sums(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``(n, sum t, sum t^2, sum p, sum t p, sum p^2)``: all a least-squares line needs.

    Every sum is NumPy's own pairwise summation (``np.add.reduce``) of exactly rounded
    elementwise products, in a fixed order set by the length alone. A dot product (``t @ p``)
    would go through BLAS, whose rounding depends on its thread count and CPU kernel: the same
    image could give a mapping, and a G-code file, that differs in its last digits from one
    machine to the next.
    """
    t = np.ascontiguousarray(t, dtype=np.float64).ravel()
    p = np.ascontiguousarray(p, dtype=np.float64).ravel()
    if t.shape != p.shape:
        raise ValueError(f"t {t.shape} and p {p.shape} must be one value per sample")
    buf = np.empty_like(t)
    add = np.add.reduce
    return np.array(
        [
            t.size,
            add(t),
            add(np.multiply(t, t, out=buf)),
            add(p),
            add(np.multiply(t, p, out=buf)),
            add(np.multiply(p, p, out=buf)),
        ],
        dtype=np.float64,
    )


def _box_line_fit(t: np.ndarray, p: np.ndarray, lo: float, hi: float):
    """Least squares ``p ~ a (1 - t) + b t`` with ``lo <= b <= a <= hi``, exactly.

    The feasible set is a triangle, so the minimum of the convex quadratic is the unconstrained
    one when feasible, else the best of the one-dimensional minima on its three edges (each
    clipped to the edge). Returns ``a, b, active`` (the constraints the answer rests on).
    """
    return _box_line_fit_sums(_line_sums(t, p), lo, hi)


def _box_line_fit_sums(sums: np.ndarray, lo: float, hi: float):
    """:func:`_box_line_fit` from the sums of :func:`_line_sums` (added over many samples)."""
    s1, st, stt, sp, stp, pp = (float(v) for v in sums)
    gram = np.array([[s1 - 2 * st + stt, st - stt], [st - stt, stt]])  # of the basis (1-t, t)
    rhs = np.array([sp - stp, stp])

    def sse(a, b):
        x = np.array([a, b])
        return float(x @ gram @ x - 2 * x @ rhs + pp)

    cands = []
    if abs(np.linalg.det(gram)) > 1e-12 * max(1.0, float(np.trace(gram)) ** 2):
        a, b = np.linalg.solve(gram, rhs)
        if lo <= b <= a <= hi:
            return float(a), float(b), ()
    # edge a = hi: b in [lo, hi]; edge b = lo: a in [lo, hi]; edge a = b in [lo, hi]
    if gram[1, 1] > 0:
        b = float(np.clip((rhs[1] - gram[0, 1] * hi) / gram[1, 1], lo, hi))
        cands.append((sse(hi, b), hi, b))
    if gram[0, 0] > 0:
        a = float(np.clip((rhs[0] - gram[0, 1] * lo) / gram[0, 0], lo, hi))
        cands.append((sse(a, lo), a, lo))
    c = float(np.clip(sp / s1, lo, hi))
    cands.append((sse(c, c), c, c))
    _, a, b = min(cands)
    active = []
    if a >= hi - 1e-12:
        active.append(f"level 0 (pore) at the upper bound {hi:.4f}")
    if b <= lo + 1e-12:
        active.append(f"top level (bone) at the lower bound {lo:.4f}")
    if abs(a - b) <= 1e-12:
        active.append("bone = pore: no decreasing mapping fits better (uniform)")
    return a, b, tuple(active)


def fit_grey_mapping(fits, regions, image_porosity, *, levels: int, theta: float, kind="fit"):
    """The linear grey -> porosity mapping that best matches the image's porosity map.

    Eq. (4) makes a bi-layer's solid fraction the mean of its two layers' solid fractions, so
    with a linear mapping the design's porosity at ``(x, y)`` is the mapping of
    ``g = (C_x(x) + C_y(y)) / 2``, the mean of the two Bezier predictions. The line
    ``p_image ~ porosity_max (1 - t) + porosity_min t`` (``t = clip(g, 0, l-1) / (l-1)``) is
    fitted by least squares over every pixel of every layer, constrained to be physical and
    reachable: ``min_porosity(theta) <= porosity_min <= porosity_max <= 0.95`` (bone no more
    porous than pore).

    Returns
    -------
    mapping : GreyToPorosity
    active : tuple of str
        The bounds the fit rests on, in words (empty when the free fit was inside them).
    """
    from scaffold.printer.spacing import GreyToPorosity

    if kind != "fit":
        raise ValueError(f"unknown porosity mapping {kind!r}; give a callable or 'fit'")
    sums = np.zeros(6)
    for (fx, fy), region, pmap in zip(fits, regions, image_porosity, strict=True):
        gx, gy = fx.samples(), fy.samples()
        ok = region & np.isfinite(pmap)
        # t on the whole grid, then the part's pixels in raster order: the same floats as
        # gathering each pixel's column and row value first (elementwise, no index arrays)
        t = gy[:, None] + gx[None, :]
        t *= 0.5
        np.clip(t, 0.0, levels - 1, out=t)
        t /= levels - 1
        sums += _line_sums(t[ok], pmap[ok])
    n, st, stt, sp, stp, _ = sums
    if n < 2:
        raise ValueError("no pixel of the part has an image porosity to fit the mapping to")
    if stt - st * st / n > 1e-18 * n and stp - st * sp / n > 0:  # the free slope's sign
        warnings.warn(
            "brighter grey goes with more pore space in this image (bone should be bright; "
            "use --invert for dark bone): the fitted mapping is uniform at the mean porosity",
            stacklevel=3,
        )
    hi, lo, active = _box_line_fit_sums(sums, min_porosity(theta=theta), PORE_CAP)
    return GreyToPorosity(levels=levels, porosity_min=lo, porosity_max=hi), active


class _PixelGrid:
    """Pixel centres of a slice in mm and their positions along walk directions."""

    def __init__(self, shape, pixel_mm, origin_mm):
        self.ny, self.nx = shape
        self.py, self.px = pixel_mm
        self.oy, self.ox = origin_mm

    def along(self, walk_deg: float) -> np.ndarray:
        """Position of each pixel along the walk direction ``n``, broadcastable to (ny, nx)."""
        n, _ = _frame(walk_deg)
        tx = (self.ox + np.arange(self.nx) * self.px) * n[0]
        ty = (self.oy + np.arange(self.ny) * self.py) * n[1]
        if abs(n[1]) < 1e-12:
            return tx[None, :]
        if abs(n[0]) < 1e-12:
            return ty[:, None]
        return tx[None, :] + ty[:, None]

    def pitch(self, t: np.ndarray) -> float:
        """Sample pitch along a walk (the pixel size in its direction)."""
        if t.shape[0] == 1:
            return self.px
        if t.shape[1] == 1:
            return self.py
        return min(self.px, self.py)


def _gaps(offsets: np.ndarray, spacings: np.ndarray) -> np.ndarray:
    if len(offsets) >= 2:
        return np.diff(offsets)
    return np.asarray(spacings[:1], dtype=np.float64)


def _gap_index(offsets: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Gap of each position: between strands ``j`` and ``j + 1``; the edge gaps held outside."""
    if len(offsets) < 2:
        return np.zeros(t.shape, dtype=np.intp)
    return np.clip(np.searchsorted(offsets, t, side="right") - 1, 0, len(offsets) - 2)


def _porosity_map(design_a, design_b, ta, tb, k) -> np.ndarray:
    """Eq. 4 on each pixel's two gaps (broadcast to the slice)."""
    ga = _gaps(*design_a)[_gap_index(design_a[0], ta)]
    gb = _gaps(*design_b)[_gap_index(design_b[0], tb)]
    return 1.0 - k * (1.0 / ga + 1.0 / gb)


@dataclass(frozen=True, kw_only=True)
class _Unit:
    """A bi-layer (or a lone layer against a fixed partner) on the pixel grid."""

    a: int
    b: int
    ta: np.ndarray
    tb: np.ndarray
    image: np.ndarray  # (ny, nx) float64, NaN outside
    compared: np.ndarray  # (ny, nx) bool
    scored: bool  # counted in the reported errors
    pitch_a: float  # pixel pitch along each walk [mm]
    pitch_b: float


def _density_bins(t_all: np.ndarray, pitch: float):
    lo, hi = float(t_all.min()), float(t_all.max())
    count = int(math.floor((hi - lo) / pitch + 1e-9)) + 1
    edges = lo - 0.5 * pitch + pitch * np.arange(count + 1)
    return edges


def _bin_of(t: np.ndarray, edges: np.ndarray) -> np.ndarray:
    pitch = edges[1] - edges[0]
    return np.clip(((t - edges[0]) / pitch).astype(np.intp), 0, len(edges) - 2)


def _fill_empty(values: np.ndarray, filled: np.ndarray) -> np.ndarray:
    if filled.all() or not filled.any():
        return values
    i = np.arange(values.size)
    return np.interp(i, i[filled], values[filled])


def _fit_unit(unit, starts, spans, *, k, max_gap, diameter, max_gap_change, partner=None):
    """The fitted strands of a unit's layers from each start: ``{label: (design_a, design_b)}``.

    ``partner``: the fixed design of layer ``b`` (a lone last layer against the one below it).
    """
    from scaffold.printer.spacing import fit_separable_density, strands_from_density

    shape = unit.compared.shape
    n_cmp = int(unit.compared.sum())
    stride = max(1, math.ceil(math.sqrt(n_cmp / 30_000)))
    sub = np.zeros(shape, dtype=bool)
    sub[::stride, ::stride] = True
    sel = unit.compared & sub
    ta = np.broadcast_to(unit.ta, shape)
    tb = np.broadcast_to(unit.tb, shape)
    img = unit.image[sel]
    solid, weight = 1.0 - img, 1.0 / img
    grid_pitch = stride * unit.pitch_a
    edges_a = _density_bins(ta[unit.compared], grid_pitch)
    ia = _bin_of(ta[sel], edges_a)
    centres_a = 0.5 * (edges_a[1:] + edges_a[:-1])
    na = len(centres_a)
    density_range = (1.0 / max_gap, 1.0 / diameter)
    single = unit.a == unit.b
    if partner is not None:
        gb = _gaps(*partner)
        ib = _gap_index(partner[0], tb[sel])
        nb, edges_b, centres_b = len(gb), None, None
    elif single:
        ib, nb, edges_b, centres_b = ia, na, edges_a, centres_a
    else:
        edges_b = _density_bins(tb[unit.compared], stride * unit.pitch_b)
        ib = _bin_of(tb[sel], edges_b)
        centres_b = 0.5 * (edges_b[1:] + edges_b[:-1])
        nb = len(centres_b)
    filled_a = np.bincount(ia, minlength=na) > 0
    filled_b = np.bincount(ib, minlength=nb) > 0
    out = {}
    for label, (design_a, design_b) in starts.items():
        u0 = 1.0 / _gaps(*design_a)[_gap_index(design_a[0], centres_a)]
        if partner is not None:
            v0 = 1.0 / gb
        elif single:
            v0 = u0
        else:
            v0 = 1.0 / _gaps(*design_b)[_gap_index(design_b[0], centres_b)]
        u, v, _ = fit_separable_density(
            solid,
            weight,
            ia,
            ib,
            size=(na, nb),
            factor=k,
            density_range=density_range,
            start=(u0, v0),
            fixed_b=partner is not None,
        )
        u = _fill_empty(u, filled_a)
        if single:
            u = 0.5 * (u + _fill_empty(v, filled_b))
        common = dict(diameter=diameter, max_gap=max_gap, max_gap_change=max_gap_change)
        new_a = strands_from_density(
            u, edges=edges_a, start=spans[0][0], stop=spans[0][1], **common
        )
        if partner is not None:
            new_b = partner
        elif single:
            new_b = new_a
        else:
            v = _fill_empty(v, filled_b)
            new_b = strands_from_density(
                v, edges=edges_b, start=spans[1][0], stop=spans[1][1], **common
            )
        out[f"fit from {label}"] = (new_a, new_b)
    return out


def _unit_error(unit, design_a, design_b, k) -> float:
    """Sum over the unit's compared pixels of ``|p_design - p_image| / p_image``."""
    pd = np.broadcast_to(_porosity_map(design_a, design_b, unit.ta, unit.tb, k), unit.image.shape)
    img = unit.image[unit.compared]
    return float(np.sum(np.abs(pd[unit.compared] - img) / img))


def _smooth_enough(design, max_gap, max_gap_change) -> bool:
    gaps = _gaps(*design)
    if gaps.size and gaps.max() > max_gap * (1 + 1e-9):
        return False
    return (
        max_gap_change is None
        or gaps.size < 2
        or np.abs(np.diff(gaps)).max() <= (max_gap_change + 1e-9)
    )


def _compare_cells(units, designs, k, count, seed) -> dict:
    """Table 1 of the paper: ``count`` random cells, mean % error of each design's cell porosity.

    A cell is where the chosen pixel lies between the same two strands of each of the bi-layer's
    layers; its image porosity is the mean of the image map over the cell's compared pixels, its
    design porosity eq. 4 on the two gaps. The same pixels (locations) are used for every design.
    """
    scored = [u for u in units if u.scored]
    sizes = np.array([int(u.compared.sum()) for u in scored])
    total = int(sizes.sum())
    if count > total:
        raise ValueError(f"--compare-cells {count} is more than the {total} compared pixels")
    rng = np.random.default_rng(seed)
    picks = np.sort(rng.choice(total, size=count, replace=False))
    starts = np.concatenate([[0], np.cumsum(sizes)])
    out = {"cells": count, "seed": seed, "locations": []}
    per_design = {name: [] for name in designs}
    for ui, unit in enumerate(scored):
        mine = picks[(picks >= starts[ui]) & (picks < starts[ui + 1])] - starts[ui]
        if mine.size == 0:
            continue
        rows, cols = np.nonzero(unit.compared)
        rows, cols = rows[mine], cols[mine]
        for name, layers in designs.items():
            da, db = layers[unit.a], layers[unit.b]
            ja = np.broadcast_to(_gap_index(da[0], unit.ta), unit.image.shape)
            jb = np.broadcast_to(_gap_index(db[0], unit.tb), unit.image.shape)
            ga, gb = _gaps(*da), _gaps(*db)
            for r, c in zip(rows, cols, strict=True):
                cell = unit.compared & (ja == ja[r, c]) & (jb == jb[r, c])
                p_img = float(unit.image[cell].mean())
                p_des = 1.0 - k * (1.0 / ga[ja[r, c]] + 1.0 / gb[jb[r, c]])
                per_design[name].append(abs(p_des - p_img) / p_img * 100.0)
        for r, c in zip(rows, cols, strict=True):
            out["locations"].append({"bilayer": [unit.a, unit.b], "pixel_yx": [int(r), int(c)]})
    for name, errs in per_design.items():
        out[f"error_{name}"] = float(np.mean(errs))
    return out


def design_from_slices(
    values: np.ndarray,
    masks: np.ndarray,
    image_porosity: np.ndarray,
    *,
    pixel_mm: tuple[float, float],
    origin_mm: tuple[float, float] = (0.0, 0.0),
    to_porosity: Callable[[np.ndarray], np.ndarray] | str,
    levels: int = 8,
    diameter: float,
    theta: float = 90.0,
    layer_height: float | None = None,
    first_walk_deg: float = 0.0,
    z0: float = 0.0,
    outline_options=None,
    outlines: Sequence | None = None,
    profile_scope: str = "part",
    bezier_points: int = 4,
    bezier_mse: float = 0.05,
    on_overlap: str = "clamp",
    spacing: str = "fit",
    max_gap: float | None = None,
    max_gap_change: float | None = None,
    compare_cells: int = 0,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> SliceDesign:
    """From image slices to a bi-layer toolpath whose porosity follows the image's.

    Three designs are made and compared on the same pixels:

    * ``'paper'``: Ahsan et al. as published: outlines, mean profiles, Bezier fits
      (Algorithm 1), a grey -> porosity mapping, eq. (3) and Algorithm 2;
    * ``'uniform'``: one spacing everywhere, for the image's mean porosity (the paper's
      Table 1 baseline);
    * ``'fit'``: every gap of each bi-layer's two layers chosen to minimise the reported error,
      ``sum |p_design - p_image| / p_image`` over the part's pixels, with eq. (4) on the local
      gaps as the design's porosity (see
      :func:`~scaffold.printer.spacing.fit_separable_density`), each gap in
      ``[D, max_gap]`` and within ``max_gap_change`` of its neighbour. It is started from both
      the uniform and the paper design, and keeps the best of the two fits and of the two
      designs themselves (the paper's only when it meets the gap bounds), so it is never worse
      than uniform and, without a gap-change bound, never worse than the paper's design.

    Each bi-layer ``(2i, 2i + 1)`` is compared with the mean of its two slices' porosity maps;
    every layer's outline is its own slice's. A lone last layer (odd count) is fitted to its
    own slice against the layer below it.

    Parameters
    ----------
    values : (L, ny, nx) float
        Per layer, the values whose profiles drive Algorithm 2: quantised grey levels (then
        ``to_porosity`` is a :class:`~scaffold.printer.spacing.GreyToPorosity`), or porosities.
    masks : (L, ny, nx) bool
        Per layer, the part (True) whose outline is printed.
    image_porosity : (L, ny, nx) float
        Per layer, the image's porosity map (NaN outside), the target.
    pixel_mm : (2,) float [mm]
        Pixel size ``(y, x)`` at print scale.
    origin_mm : (2,) float [mm]
        Machine position ``(y, x)`` of pixel ``[0, 0]``.
    to_porosity : callable or 'fit'
        Profile value(s) -> porosity; ``'fit'``: a :class:`GreyToPorosity` fitted to the
        image's porosity map within the reachable range (see :func:`fit_grey_mapping`).
    levels : int
        Quantisation levels of ``values`` (for ``'fit'``).
    diameter, theta, layer_height, first_walk_deg, z0, on_overlap
        See :func:`plan_toolpath`.
    outline_options : OutlineOptions, optional
    outlines : sequence of shapely MultiPolygon [mm], optional
        Each layer's outline, already traced (at ``origin_mm``) from ``masks``, which are then
        taken as already cleaned; default: cleaned and traced here.
    profile_scope : {'part', 'image'}
        Column/row means over the part's pixels, or over the whole slice (the paper).
    bezier_points, bezier_mse : int, float
        Algorithm 1's initial segment size ``s`` and error threshold ``E_thr``.
    spacing : {'fit', 'paper', 'uniform'}
        Which design is printed.
    max_gap : float [mm], optional
        Largest printable gap (default eq. 3 at porosity 0.95).
    max_gap_change : float [mm], optional
        Largest change between neighbouring gaps of the fitted design.
    compare_cells : int
        ``K > 0``: also the paper's Table 1, the mean % error of ``K`` random cells (seeded).
    seed : int
    progress : callable, optional

    Returns
    -------
    SliceDesign
    """
    from scaffold.printer.contours import OutlineOptions, clean_mask, slice_outline
    from scaffold.printer.spacing import solid_factor

    if profile_scope not in PROFILE_SCOPES:
        raise ValueError(
            f"unknown profile scope {profile_scope!r}; valid: {', '.join(PROFILE_SCOPES)}"
        )
    if spacing not in SPACING_METHODS:
        raise ValueError(f"unknown spacing {spacing!r}; valid: {', '.join(SPACING_METHODS)}")
    # each layer is read as float64 when it is used (the same values as converting the whole
    # stack first, without two stack-sized copies)
    values, image_porosity = np.asarray(values), np.asarray(image_porosity)
    for name, a in (("values", values), ("porosity maps", image_porosity)):
        if a.dtype.kind not in "biuf":
            raise TypeError(f"{name} must be a numeric array, got dtype {a.dtype}")
    masks = np.asarray(masks, dtype=bool)
    if not (values.shape == masks.shape == image_porosity.shape) or values.ndim != 3:
        raise ValueError(
            f"values {values.shape}, masks {masks.shape} and porosity maps "
            f"{image_porosity.shape} must be the same (layers, ny, nx)"
        )
    d = float(diameter)
    k = solid_factor(diameter=d, theta=theta)
    lo_p = min_porosity(theta=theta)
    gap_hi = (
        spacing_from_porosity(PORE_CAP, diameter=d, theta=theta) if max_gap is None else max_gap
    )
    if not (math.isfinite(gap_hi) and gap_hi >= d):
        raise ValueError(f"largest gap {gap_hi!r} mm must be at least the strand diameter {d:g} mm")
    if max_gap_change is not None and not (math.isfinite(max_gap_change) and max_gap_change >= 0):
        raise ValueError(f"max gap change must be a number of mm >= 0, got {max_gap_change!r}")
    if int(compare_cells) != compare_cells or compare_cells < 0:
        raise ValueError(f"compare cells must be a whole number >= 0, got {compare_cells!r}")
    options = outline_options or OutlineOptions()
    py_mm, px_mm = (float(v) for v in pixel_mm)
    oy, ox = (float(v) for v in origin_mm)
    n_layers, ny, nx = values.shape
    if outlines is not None and len(outlines) != n_layers:
        raise ValueError(f"{len(outlines)} outlines for {n_layers} layers")
    traced, porosity, regions, profiles = [], [], [], []
    chosen = [to_porosity]  # the mapping the profile closures use (set below when fitted)
    for i in range(n_layers):
        if outlines is None:
            region = clean_mask(masks[i], pixel_mm=(py_mm, px_mm), options=options)
            outline = slice_outline(
                region, pixel_mm=(py_mm, px_mm), origin_mm=(oy, ox), options=options, cleaned=True
            )
        else:
            region, outline = masks[i], outlines[i]
        if outline.is_empty:
            raise ValueError(
                f"slice of layer {i} has no part left after cleaning the outline (empty "
                "segmentation, or islands smaller than --min-area)"
            )
        profiles.extend(_profiles(values[i].astype(np.float64), region, profile_scope))
        traced.append(outline)
        regions.append(region)
    # Algorithm 1 on every layer's two profiles at once (fit_bezier's fits)
    fitted = _fit_profiles(profiles, initial_points=bezier_points, mse_threshold=bezier_mse)
    fits = list(zip(fitted[0::2], fitted[1::2], strict=True))
    for fx, fy in fits:
        porosity.append(
            (
                _profile_porosity(fx, ox, px_mm, nx, chosen),
                _profile_porosity(fy, oy, py_mm, ny, chosen),
            )
        )
    mapping, bounds_active = to_porosity, ()
    if isinstance(to_porosity, str):
        mapping, bounds_active = fit_grey_mapping(
            fits,
            regions,
            (m.astype(np.float64) for m in image_porosity),
            levels=levels,
            theta=theta,
            kind=to_porosity,
        )
    chosen[0] = mapping
    walks = [first_walk_deg + (theta if i % 2 else 0.0) for i in range(n_layers)]
    spans = [layer_span(o, walk_deg=w, diameter=d)[1:] for o, w in zip(traced, walks, strict=True)]
    grid = _PixelGrid((ny, nx), (py_mm, px_mm), (oy, ox))
    along = {w: grid.along(w) for w in set(walks)}

    # the units compared: bi-layers (0, 1), (2, 3), ...; a lone last layer; one layer alone
    pairs = [(a, a + 1) for a in range(0, n_layers - 1, 2)] or [(0, 0)]
    units = []
    for a, b in pairs + ([(n_layers - 1, n_layers - 2)] if n_layers % 2 and n_layers > 1 else []):
        part = regions[a] & regions[b]
        ia, ib = image_porosity[a].astype(np.float64), image_porosity[b].astype(np.float64)
        img = np.where(np.isfinite(ia) & np.isfinite(ib), 0.5 * (ia + ib), ia if a == b else np.nan)
        lone = (a, b) not in pairs
        if lone:
            img = ia
        img = np.where(part, img, np.nan)
        compared = np.isfinite(img) & (np.nan_to_num(img) >= MIN_COMPARED_POROSITY)
        compared &= math.isfinite(spans[a][0]) and math.isfinite(spans[b][0])
        ta, tb = along[walks[a]], along[walks[b]]
        unit = _Unit(
            a=a,
            b=b,
            ta=ta,
            tb=tb,
            image=img,
            compared=compared,
            scored=not lone,
            pitch_a=grid.pitch(ta),
            pitch_b=grid.pitch(tb),
        )
        units.append(unit)
    scored = [u for u in units if u.scored]
    n_compared = sum(int(u.compared.sum()) for u in scored)
    if n_compared == 0:
        raise ValueError("no pixel has both a design and an image porosity to compare")
    # the uniform design: the mean porosity of the part's image, every pixel counted
    finite = [u.image[np.isfinite(u.image)] for u in scored]
    mean_img = float(np.concatenate(finite).mean())
    p_gap_hi = float(cell_porosity(gap_hi, gap_hi, diameter=d, theta=theta))
    uniform = float(np.clip(mean_img, lo_p, min(p_gap_hi, 0.999)))
    l_uniform = spacing_from_porosity(uniform, diameter=d, theta=theta)

    designs: dict[str, list] = {"paper": [], "uniform": [], "fit": [None] * n_layers}
    for i in range(n_layers):
        vmin, vmax = spans[i]
        if not math.isfinite(vmin):
            empty = (np.zeros(0), np.zeros(0))
            designs["paper"].append(empty)
            designs["uniform"].append(empty)
            continue
        px_fn, py_fn = porosity[i]
        designs["paper"].append(
            paper_offsets(
                traced[i],
                walk_deg=walks[i],
                porosity_x=px_fn,
                porosity_y=py_fn,
                diameter=d,
                theta=theta,
                on_overlap=on_overlap,
                span=(vmin, vmax),
            )
        )
        first = min(vmin + 0.5 * l_uniform, 0.5 * (vmin + vmax))
        offs = first + l_uniform * np.arange(int(math.floor((vmax - first) / l_uniform + 1e-9)) + 1)
        designs["uniform"].append((offs, np.full(offs.size, l_uniform)))

    errors = {"fit": 0.0, "paper": 0.0, "uniform": 0.0}
    choice = []
    for unit in units:
        a, b = unit.a, unit.b
        if not unit.compared.any():
            for i in {a, b} if unit.scored else {a}:
                designs["fit"][i] = designs["uniform"][i]
            continue
        starts = {m: (designs[m][a], designs[m][b]) for m in ("uniform", "paper")}
        partner = None
        if not unit.scored:  # the lone last layer against the fitted layer below it
            partner = designs["fit"][b]
            starts = {m: (designs[m][a], partner) for m in ("uniform", "paper")}
        cands = _fit_unit(
            unit,
            starts,
            (spans[a], spans[b]),
            k=k,
            max_gap=gap_hi,
            diameter=d,
            max_gap_change=max_gap_change,
            partner=partner,
        )
        for m, pair in starts.items():
            if all(_smooth_enough(x, gap_hi, max_gap_change) for x in pair):
                cands[m] = pair
        scores = {name: _unit_error(unit, *pair, k) for name, pair in cands.items()}
        best = min(scores, key=lambda name: (scores[name], name != "uniform"))
        designs["fit"][a] = cands[best][0]
        if unit.scored:
            designs["fit"][b] = cands[best][1]
            choice.append(best)
            errors["fit"] += scores[best]
            for m in ("paper", "uniform"):
                errors[m] += scores[m] if m in scores else _unit_error(unit, *starts[m], k)
    for m in errors:
        errors[m] *= 100.0 / n_compared
    tp = plan_toolpath(
        traced,
        offsets=designs[spacing],
        diameter=d,
        layer_height=layer_height,
        theta=theta,
        first_walk_deg=first_walk_deg,
        z0=z0,
        on_overlap=on_overlap,
        progress=progress,
    )
    dmaps, imaps = [], []
    comparison = {}
    for j, unit in enumerate(scored):
        for m in SPACING_METHODS if j == 0 else (spacing,):
            pd = _porosity_map(designs[m][unit.a], designs[m][unit.b], unit.ta, unit.tb, k)
            pd = np.where(np.isfinite(unit.image), np.broadcast_to(pd, unit.image.shape), np.nan)
            if j == 0:
                comparison[m] = pd.astype(np.float32)
            if m == spacing:
                dmaps.append(pd)
        imaps.append(unit.image)
    cells = None
    if compare_cells:
        cells = _compare_cells(units, designs, k, int(compare_cells), int(seed))
    return SliceDesign(
        toolpath=tp,
        spacing=spacing,
        mapping=mapping,
        mapping_bounds=bounds_active,
        fits=fits,
        design_maps=np.asarray(dmaps, dtype=np.float32),
        image_maps=np.asarray(imaps, dtype=np.float32),
        comparison_maps=comparison,
        porosity_error_proposed=errors[spacing],
        porosity_error_fit=errors["fit"],
        porosity_error_paper=errors["paper"],
        porosity_error_uniform=errors["uniform"],
        fit_choice=tuple(choice),
        uniform_porosity=uniform,
        compared_pixels=n_compared,
        max_gap_mm=float(gap_hi),
        max_gap_change_mm=None if max_gap_change is None else float(max_gap_change),
        compare_cells=cells,
    )
