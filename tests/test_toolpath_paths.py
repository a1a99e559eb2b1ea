"""Strands clipped to outlines with holes, joined zigzags, layer alternation, outlines from masks.

Known answers: lengths of chords through squares and discs, polygon areas of pixel phantoms.
"""

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, box

from scaffold.printer.contours import OutlineOptions, slice_outline
from scaffold.printer.spacing import spacing_from_porosity
from scaffold.printer.toolpath import clip_strands, join_strands, plan_toolpath


def const(p):
    return lambda x: np.full(np.shape(x), p)


def test_clip_strands_square_with_square_hole():
    region = box(0, 0, 10, 10).difference(box(3, 3, 7, 7))
    offsets = np.arange(0.5, 10.0, 1.0)  # x = 0.5 .. 9.5, walking along X (vertical strands)
    strands = clip_strands(region, walk_deg=0.0, offsets=offsets)
    # x = 3.5 .. 6.5 (4 strands) are cut by the hole into two 3 mm pieces; the rest are 10 mm
    pieces = {}
    for k, p0, p1 in strands:
        assert p0[1] <= p1[1]
        assert p0[0] == pytest.approx(offsets[k]) and p1[0] == pytest.approx(offsets[k])
        pieces.setdefault(k, []).append(p1[1] - p0[1])
    for k, x in enumerate(offsets):
        expected = [3.0, 3.0] if 3 < x < 7 else [10.0]
        np.testing.assert_allclose(sorted(pieces[k]), expected, atol=1e-9)


def test_clip_strands_disc_chords():
    r = 5.0
    disc = Point(0, 0).buffer(r, quad_segs=256)
    offsets = np.array([-4.0, -2.5, 0.0, 1.0, 3.0])
    strands = clip_strands(disc, walk_deg=90.0, offsets=offsets)  # walking along Y
    for k, p0, p1 in strands:
        assert p0[1] == pytest.approx(offsets[k]) and p1[1] == pytest.approx(offsets[k])
        chord = 2 * math.sqrt(r * r - offsets[k] ** 2)
        assert np.linalg.norm(p1 - p0) == pytest.approx(chord, rel=1e-4)


def test_join_rectangle_is_one_continuous_zigzag():
    region = box(0, 0, 10, 4)
    offsets = np.arange(0.5, 10.0, 1.0)
    strands = clip_strands(region, walk_deg=0.0, offsets=offsets)
    paths = join_strands(region, strands, np.ones(len(offsets)))
    assert len(paths) == 1
    pts = paths[0].points
    # 10 strands of 4 mm plus 9 links of 1 mm along the boundary
    assert paths[0].length_mm == pytest.approx(10 * 4 + 9 * 1.0)
    assert np.isnan(paths[0].spacing_mm).sum() == 9
    assert shapely.contains_xy(region.buffer(1e-9), pts[:, 0], pts[:, 1]).all()


def test_join_links_take_the_short_way_round_also_across_the_ring_start():
    # the ring starts mid-way along the top edge, at (5, 4): the top link between the
    # strands at x = 4.5 and 5.5 runs across it (the arc wraps past distance 0), the others
    # go forward or backward along the ring, whichever is shorter (1 mm each, never 27 mm)
    from shapely.geometry import Polygon

    region = Polygon([(5, 4), (0, 4), (0, 0), (10, 0), (10, 4)])
    offsets = np.arange(0.5, 10.0, 1.0)
    strands = clip_strands(region, walk_deg=0.0, offsets=offsets)
    paths = join_strands(region, strands, np.ones(len(offsets)))
    assert len(paths) == 1
    pts, spc = paths[0].points, paths[0].spacing_mm
    assert paths[0].length_mm == pytest.approx(10 * 4 + 9 * 1.0)
    assert np.isnan(spc).sum() == 10  # 9 links, the one across (5, 4) in two pieces
    np.testing.assert_allclose(np.sort(pts[1:][np.isnan(spc)][:, 0]), np.sort(
        [1.5, 2.5, 3.5, 4.5, 5.0, 5.5, 6.5, 7.5, 8.5, 9.5]), atol=1e-12)  # fmt: skip
    assert [5.0, 4.0] in pts.tolist()  # the ring's start vertex is on the wrapped link


def test_join_with_hole_covers_every_strand_once_and_links_on_boundary():
    region = box(0, 0, 10, 10).difference(Point(5, 5).buffer(2.0))
    offsets = np.arange(0.5, 10.0, 0.8)
    strands = clip_strands(region, walk_deg=0.0, offsets=offsets)
    paths = join_strands(region, strands, np.full(len(offsets), 0.8))
    assert 2 <= len(paths) <= 4  # the hole splits the sweep; not one path per strand
    strand_total = sum(np.linalg.norm(p1 - p0) for _, p0, p1 in strands)
    deposited = 0.0
    boundary = region.boundary
    for path in paths:
        seg = np.linalg.norm(np.diff(path.points, axis=0), axis=1)
        strand_seg = np.isfinite(path.spacing_mm)
        deposited += seg[strand_seg].sum()
        link_pts = path.points[1:][~strand_seg]
        if len(link_pts):
            assert shapely.distance(boundary, shapely.points(link_pts)).max() < 1e-6
            assert seg[~strand_seg].sum() <= 3 * 0.8 * (len(strands))  # links are short
    assert deposited == pytest.approx(strand_total)


def test_layers_alternate_and_stay_half_a_strand_inside():
    d = 0.4
    outline = box(10, 10, 30, 20).difference(Point(20, 15).buffer(3.0))
    tp = plan_toolpath([outline] * 4, [(const(0.6), const(0.6))] * 4, diameter=d)
    spacing = spacing_from_porosity(0.6, diameter=d)
    assert [layer.walk_deg for layer in tp.layers] == [0.0, 90.0, 0.0, 90.0]
    np.testing.assert_allclose([layer.z_mm for layer in tp.layers], [0.4, 0.8, 1.2, 1.6])
    inside = outline.buffer(-d / 2 + 1e-6)
    for layer in tp.layers:
        np.testing.assert_allclose(np.diff(layer.offsets_mm), spacing)
        for path in layer.paths:
            seg = path.points[1:] - path.points[:-1]
            strand = np.isfinite(path.spacing_mm)
            if layer.walk_deg == 0.0:  # walking along X: strands parallel to Y
                np.testing.assert_allclose(seg[strand, 0], 0.0, atol=1e-9)
            else:
                np.testing.assert_allclose(seg[strand, 1], 0.0, atol=1e-9)
            pts = path.points
            assert shapely.contains_xy(inside, pts[:, 0], pts[:, 1]).all()
    # Fewer deposition paths than strands: strands are joined
    assert all(len(layer.paths) < len(layer.offsets_mm) / 3 for layer in tp.layers)
    assert tp.material_volume_mm3 == pytest.approx(tp.deposited_length_mm * math.pi * d * d / 4)


def test_theta_sets_the_second_walk_direction():
    tp = plan_toolpath(
        [box(0, 0, 10, 10)] * 2, [(const(0.7), const(0.7))] * 2, diameter=0.3, theta=60.0
    )
    assert [layer.walk_deg for layer in tp.layers] == [0.0, 60.0]
    spacing = spacing_from_porosity(0.7, diameter=0.3, theta=60.0)
    np.testing.assert_allclose(np.diff(tp.layers[1].offsets_mm), spacing)
    a = math.radians(60.0 + 90.0)  # strands of the second layer run at walk + 90
    for path in tp.layers[1].paths:
        seg = np.diff(path.points, axis=0)[np.isfinite(path.spacing_mm)]
        cross = seg[:, 0] * math.sin(a) - seg[:, 1] * math.cos(a)
        np.testing.assert_allclose(cross, 0.0, atol=1e-9)


def test_plan_refuses_bad_input():
    with pytest.raises(ValueError, match="one of each per layer"):
        plan_toolpath([box(0, 0, 1, 1)], [], diameter=0.25)
    with pytest.raises(ValueError, match="layer height"):
        plan_toolpath([box(0, 0, 1, 1)], [(const(0.6),) * 2], diameter=0.25, layer_height=1.0)
    with pytest.raises(ValueError, match="positive"):
        plan_toolpath([box(0, 0, 1, 1)], [(const(0.6),) * 2], diameter=-1)


def _ring_mask(n=101, r_out=40, r_in=15):
    yy, xx = np.mgrid[:n, :n]
    rr = np.hypot(yy - n // 2, xx - n // 2)
    return (rr <= r_out) & (rr > r_in)


def test_outline_of_a_ring_phantom_has_its_hole_and_area():
    mask = _ring_mask()
    outline = slice_outline(mask, pixel_mm=(0.1, 0.2), origin_mm=(5.0, 1.0))
    assert len(outline.geoms) == 1
    poly = outline.geoms[0]
    assert len(poly.interiors) == 1
    # traced at the 0.5 level: area within 1 % of the pixel count times the pixel area
    assert poly.area == pytest.approx(mask.sum() * 0.02, rel=0.01)
    # x = 1 + col * 0.2, y = 5 + row * 0.1: centre pixel (50, 50) -> (11, 10)
    c = poly.centroid
    assert (c.x, c.y) == pytest.approx((11.0, 10.0), abs=0.02)
    assert 40 * 0.2 - 0.15 < (poly.bounds[2] - poly.bounds[0]) / 2 < 40 * 0.2 + 0.15


def test_outline_options_fill_small_holes_close_gaps_and_drop_islands():
    mask = np.zeros((80, 80), dtype=bool)
    mask[10:70, 10:70] = True
    mask[20:23, 20:23] = False  # small hole (9 px = 0.09 mm^2 at 0.1 mm)
    mask[40:60, 40:60] = False  # large hole (4 mm^2)
    mask[2:4, 75:77] = True  # island (0.04 mm^2)
    mask[10:70, 30] = False  # a 1-pixel crack through the part
    raw = slice_outline(mask, pixel_mm=(0.1, 0.1))
    assert len(raw.geoms) == 3  # crack splits the square; plus the island
    opts = OutlineOptions(close_mm=0.2, min_hole_mm2=0.5, min_area_mm2=0.1, simplify_mm=0.01)
    clean = slice_outline(mask, pixel_mm=(0.1, 0.1), options=opts)
    assert len(clean.geoms) == 1
    assert len(clean.geoms[0].interiors) == 1
    hole = shapely.Polygon(clean.geoms[0].interiors[0])
    assert hole.area == pytest.approx(4.0, rel=0.1)


@pytest.mark.parametrize("walk", [0.0, 90.0, 30.0, 135.0])
def test_clip_strands_agrees_with_shapely_intersection(walk):
    # a wavy plate with a round and a square hole: pieces from the boundary crossings are the
    # LineStrings of shapely's line-polygon intersection
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    outer = np.column_stack([10 * np.cos(t) * (1 + 0.15 * np.sin(5 * t)), 7 * np.sin(t)])
    region = (
        shapely.Polygon(outer).difference(Point(-3, 0).buffer(2.0)).difference(box(2, -2, 5, 3))
    )
    offsets = np.linspace(-12, 12, 57)
    ours = clip_strands(region, walk_deg=walk, offsets=offsets, min_length=0.2)
    a = math.radians(walk)
    n, d = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    ref = []
    for k, c in enumerate(offsets):
        line = shapely.LineString([c * n - 30 * d, c * n + 30 * d])
        g = line.intersection(region)
        for piece in getattr(g, "geoms", [g]):
            if piece.geom_type == "LineString" and piece.length >= 0.2:
                q0, q1 = np.asarray(piece.coords)[[0, -1]]
                if q0 @ d > q1 @ d:
                    q0, q1 = q1, q0
                ref.append((k, q0, q1))
    ref.sort(key=lambda s: (s[0], s[1] @ d))
    assert [s[0] for s in ours] == [s[0] for s in ref]
    np.testing.assert_allclose([s[1] for s in ours], [s[1] for s in ref], atol=1e-9)
    np.testing.assert_allclose([s[2] for s in ours], [s[2] for s in ref], atol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_bit_packed_closing_equals_scikit_images(seed):
    """The outline's closing (rows packed 64 pixels a word) gives scikit-image's
    ``isotropic_closing`` pixel for pixel, square and rectangular pixels, masks up to and past
    one 64-bit word."""
    from skimage.morphology import isotropic_closing

    from scaffold.printer.contours import _closing, _disc_rows

    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(20, 90)), int(rng.integers(20, 150)))
    mask = rng.random(shape) > rng.uniform(0.4, 0.9)
    pixel = (float(rng.uniform(0.05, 0.2)), float(rng.uniform(0.05, 0.2)))
    radius = float(rng.uniform(0.1, 0.8))
    assert _disc_rows(radius, pixel) is not None  # the packed path, not the fallback
    np.testing.assert_array_equal(
        _closing(mask, radius, pixel), isotropic_closing(mask, radius, spacing=pixel)
    )


@pytest.mark.parametrize("seed", range(8))
def test_traced_contours_equal_find_contours(seed):
    """The outline's tracer gives ``skimage.measure.find_contours`` exactly: the same rings in
    the same order, each with the same start point, direction and coordinates (the Douglas-
    Peucker simplification that follows depends on all of them). Smoothed padded masks (closed
    rings, nested holes, saddles), and open contours and binary images (skimage's own path)."""
    from scipy import ndimage
    from skimage.measure import find_contours

    from scaffold.printer.contours import _closed_rings, trace_contours

    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(5, 120)), int(rng.integers(5, 160)))
    mask = ndimage.binary_opening(rng.random(shape) > rng.uniform(0.3, 0.7))
    images = [
        ndimage.gaussian_filter(np.pad(mask.astype(np.float64), 1), sigma=rng.uniform(0.5, 2)),
        np.pad(mask.astype(np.float64), 1),  # binary: every point mid-edge, saddles
        ndimage.gaussian_filter(rng.random(shape), 1.0),  # contours open at the edge
    ]
    for k, f in enumerate(images):
        level = 0.5 if k < 2 else float(np.median(f))
        ref = find_contours(f, level)
        got = trace_contours(f, level)
        if k < 2:
            assert _closed_rings(f, level) is not None  # the array path, not the fallback
        assert len(got) == len(ref)
        for a, b in zip(got, ref, strict=True):
            np.testing.assert_array_equal(a, b)


def test_traced_contours_fall_back_at_a_value_on_the_level():
    """A pixel exactly at the level puts a contour point on a pixel centre, where skimage may
    join segments its own way: its result, through its own code."""
    from skimage.measure import find_contours

    from scaffold.printer.contours import _closed_rings, trace_contours

    f = np.zeros((7, 7))
    f[2:5, 2:5] = 1.0
    f[3, 1] = 0.5
    assert _closed_rings(f, 0.5) is None
    got, ref = trace_contours(f, 0.5), find_contours(f, 0.5)
    assert len(got) == len(ref)
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_array_equal(a, b)


def test_outline_of_a_cleaned_mask_is_traced_as_it_is():
    """Tracing an already cleaned mask (``cleaned=True``) gives the outline of the raw slice:
    cleaning is idempotent, so the design traces each layer's part once."""
    from scipy import ndimage

    from scaffold.printer.contours import clean_mask

    rng = np.random.default_rng(3)
    mask = ndimage.gaussian_filter(rng.random((90, 120)), 3) > 0.5
    opts = OutlineOptions(
        close_mm=0.3, min_hole_mm2=0.5, min_area_mm2=0.4, smooth_mm=0.1, simplify_mm=0.05
    )
    region = clean_mask(mask, pixel_mm=(0.1, 0.1), options=opts)
    once = slice_outline(region, pixel_mm=(0.1, 0.1), options=opts, cleaned=True)
    assert not once.is_empty
    assert once.wkb == slice_outline(mask, pixel_mm=(0.1, 0.1), options=opts).wkb
    again = clean_mask(region, pixel_mm=(0.1, 0.1), options=opts)
    np.testing.assert_array_equal(again, region)
