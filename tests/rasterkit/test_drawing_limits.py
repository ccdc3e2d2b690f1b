"""Far and huge geometry, up to float32's range, in both presets: lines and boxes draw
what their true geometry gives inside the raster, nothing overflows and nothing far
away costs time (issue #9, points 3 and 4).

Expectations are independent of the clipping code: the true line's pixels computed in
exact rational arithmetic, unclipped OpenCV drawing of the same line where it fits in
int32, shapely's square-meets-geometry test on the box restricted to a window around
the raster, and hand-computed pixels.
"""

from __future__ import annotations

import functools
import math
from fractions import Fraction

import cv2
import numpy as np
import pytest
import shapely

from rasterkit.frame import AgentFrame, Geometry
from rasterkit.layers import OtherAgentsLayer, ReferenceRoadmapLayer, RoadmapLayer
from rasterkit.layers.clip import clip_boxes, clip_polylines, clip_segments, image_rect, inside
from rasterkit.layers.draw import draw_polylines
from rasterkit.scene import CURRENT

# Overflow and invalid-cast warnings are failures here too.
pytestmark = pytest.mark.filterwarnings("error")

G = Geometry()  # the default geometry, which ``hand.render`` draws in
W = H = 224
HALF = Fraction(1, 2)


# ------------------------------------------------------------------ exact geometry
def _exact_pixel(frame: AgentFrame, xy) -> tuple[Fraction, Fraction]:
    """World point -> pixel in exact arithmetic, on the frame's (float) affine map."""
    m = [[Fraction(float(v)) for v in row] for row in frame.pixel_affine]
    x, y = Fraction(float(xy[0])), Fraction(float(xy[1]))
    return (m[0][0] * x + m[0][1] * y + m[0][2], m[1][0] * x + m[1][1] * y + m[1][2])


def _round(v: Fraction) -> int:
    return math.floor(v + HALF)


def _true_line(p, q) -> np.ndarray:
    """Mask of the semantic layer's line rule, exactly: along the major axis one pixel
    per step from the rounded start to the rounded end, the true line's minor
    coordinate rounded."""
    mask = np.zeros((H, W), bool)
    steep = abs(q[1] - p[1]) > abs(q[0] - p[0])
    (u0, v0), (u1, v1) = ((p[1], p[0]), (q[1], q[0])) if steep else (p, q)
    if u1 < u0:
        u0, v0, u1, v1 = u1, v1, u0, v0
    slope = (v1 - v0) / (u1 - u0) if u1 != u0 else Fraction(0)
    for u in range(max(_round(u0), 0), min(_round(u1), (H if steep else W) - 1) + 1):
        v = _round(v0 + (u - u0) * slope)
        if 0 <= v < W:
            mask[(u, v) if steep else (v, u)] = True
    return mask


def _line_scene(hand, rng: np.random.Generator, distance: float):
    """A target somewhere with some heading, and one lane from a point inside its raster
    to a point ``distance`` metres away; also the two world points (float32, as stored)."""
    target = rng.uniform(-2000, 2000, 2)
    sc = hand.scene(hand.agents([tuple(target)], heading=[float(rng.uniform(-np.pi, np.pi))]))
    frame = AgentFrame.for_agent(sc, 0, G)
    pixel = rng.uniform(8, W - 8, 2)
    near = frame.to_world((pixel - np.asarray(G.target_pixel)) / G.pixels_per_metre)
    angle = rng.uniform(-np.pi, np.pi)
    far = near + distance * np.array([math.cos(angle), math.sin(angle)])
    rg = hand.roadgraph([(7, 1, [tuple(near), tuple(far)])])
    sc = hand.scene(sc.agents, rg)
    return sc, frame, rg.xy[0], rg.xy[1]


# ------------------------------------------------------------------ map lines
@pytest.mark.parametrize("distance", [1e7, 1e30, 3e38])
def test_far_lines_draw_the_true_line_in_the_default_preset(hand, distance):
    rng = np.random.default_rng(int(math.log10(distance)))
    for k in range(12):
        sc, frame, near, far = _line_scene(hand, rng, distance)
        got = hand.render(RoadmapLayer(), sc)[0] > 0  # map_lanes
        want = _true_line(_exact_pixel(frame, near), _exact_pixel(frame, far))
        assert want.sum() >= 8
        np.testing.assert_array_equal(got, want, err_msg=f"line {k}")


@pytest.mark.parametrize("distance", [1e7, 1e30, 3e38])
def test_far_lines_draw_the_true_line_in_the_reference_preset(hand, distance):
    """OpenCV's drawing of the same line ended 2**29 fixed-point units (1/512 px) from
    its near end, in int32 and beyond the raster: the far end changes nothing."""
    rng = np.random.default_rng(10 + int(math.log10(distance)))
    for k in range(12):
        sc, frame, near, far = _line_scene(hand, rng, distance)
        got = hand.render(ReferenceRoadmapLayer(), sc)[0] != 255
        p, q = (np.array(_exact_pixel(frame, xy), dtype=object) * 512 for xy in (near, far))
        stop = p + (q - p) * (Fraction(2**29) / max(abs(q[0] - p[0]), abs(q[1] - p[1])))
        line = np.array([[int(v) for v in p], [int(v) for v in stop]], np.int32)  # truncated
        want = np.zeros((H, W), np.uint8)
        cv2.polylines(want, [line], False, 1, 1, cv2.LINE_8, 9)
        assert want.sum() >= 8
        np.testing.assert_array_equal(got, want > 0, err_msg=f"line {k}")


@pytest.mark.parametrize("layer", [RoadmapLayer(), ReferenceRoadmapLayer()])
def test_far_axis_lines_hand_computed(hand, layer):
    """Target at the origin facing +x: a lane at y = 20.7 m from x = 10.3 m to 1e30 m is
    row 112 + 20.7 * 1.3125 = 139.17 -> 139, columns from 56 + 10.3 * 1.3125 = 69.52 -> 70
    to the edge; one from -1e30 to 1e30 m fills the row; one down to y = -3e38 m at
    x = 30.1 m (column 95.5 + 0.01 -> 96) runs from row 112 - 7.5 * 1.3125 -> 102 up."""
    sc = hand.scene(
        hand.agents([(0.0, 0.0)]),
        hand.roadgraph(
            [
                (1, 1, [(10.3, 20.7), (1e30, 20.7)]),
                (2, 1, [(-1e30, -30.5), (1e30, -30.5)]),
                (3, 1, [(30.1, -7.5), (30.1, -3e38)]),
            ]
        ),
    )
    out = hand.render(layer, sc)[0]
    drawn = out != layer.background[0]
    want = np.zeros((H, W), bool)
    want[139, 70:] = True
    want[round(112 - 30.5 * 1.3125), :] = True  # 71.97 -> 72
    want[: 102 + 1, 96] = True
    np.testing.assert_array_equal(drawn, want)


def test_clipping_changes_no_pixel_of_lines_that_fit():
    """The compiled line kernel on random polylines reaching 4e6 px away (in int32 at
    9 bits): every segment clipped (a safe rectangle of nothing) or none, same pixels."""
    rng = np.random.default_rng(3)
    rect, nothing = image_rect(W, H, 2.0), (0.0, 0.0, 0.0, 0.0)
    for closed in (False, True):
        for k in range(300):
            n = int(rng.integers(1, 5))
            pts = rng.uniform(-20, W + 20, (n, 2))
            far = rng.random(n) < 0.6
            pts[far] = rng.uniform(-4e6, 4e6, (int(far.sum()), 2))
            lines = pts, np.array([0, n]), np.array([0]), np.array([200])
            want = np.zeros((H, W), np.uint8)
            draw_polylines(want, *lines, closed)
            got = np.zeros((H, W), np.uint8)
            draw_polylines(got, *clip_polylines(*lines, closed, rect, nothing), closed)
            np.testing.assert_array_equal(got, want, err_msg=f"{closed} {k}")


def test_reference_clipping_changes_no_pixel_of_lines_that_fit(hand):
    """Map points 1.6e6-3.2e6 m away fit OpenCV's int32 but lie beyond the reference
    layer's safe square (2**30 units): the layer clips their segments there and draws
    exactly what OpenCV draws unclipped."""
    rng = np.random.default_rng(4)
    tested = 0
    while tested < 150:
        sc, frame, near, far = _line_scene(hand, rng, float(rng.uniform(1.6e6, 3.1e6)))
        fixed = frame.to_fixed_float(np.stack([near, far]).astype(np.float64))
        if not 2**30 < np.abs(fixed).max() < 2**31 - 1:
            continue
        tested += 1
        got = hand.render(ReferenceRoadmapLayer(), sc)[0] != 255
        want = np.zeros((H, W), np.uint8)
        cv2.polylines(want, [fixed.astype(np.int32)], False, 1, 1, cv2.LINE_8, 9)
        np.testing.assert_array_equal(got, want > 0, err_msg=f"line {tested}")


def test_clip_segments_keeps_inside_ends_and_moves_far_ones_from_the_near_end():
    rect = (0.0, 0.0, 10.0, 10.0)
    p = np.array([[2.0, 3.0], [-1e30, 5.0], [-5.0, -5.0], [20.0, 1.0], [-1e38, -1e38]])
    q = np.array([[7.0, 8.0], [5.0, 5.0], [15.0, 15.0], [30.0, 1.0], [1e38, 1e38]])
    keep, p2, q2 = clip_segments(p, q, rect)
    assert keep.tolist() == [True, True, True, False, True]
    assert (p2[0] == p[0]).all() and (q2[:2] == q[:2]).all()  # bit for bit
    assert p2[1].tolist() == [0.0, 5.0]
    np.testing.assert_allclose(p2[2], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(q2[2], [10.0, 10.0], atol=1e-12)
    assert np.isfinite(p2[4]).all() and np.isfinite(q2[4]).all()


def test_far_stop_signs_and_single_points_draw_nothing_and_warn_nothing(hand):
    rg = hand.roadgraph([(1, 17, [(1e30, 3.0)]), (2, 17, [(5.0, 3e38)]), (3, 1, [(-3e38, 0.0)])])
    sc = hand.scene(hand.agents([(0.0, 0.0)]), rg)
    assert not hand.render(RoadmapLayer(), sc).any()
    assert (hand.render(ReferenceRoadmapLayer(), sc) == 255).all()
    near = hand.roadgraph([(1, 17, [(5.0, 3.0)])])  # a stop sign in the raster still shows
    assert hand.render(RoadmapLayer(), hand.scene(hand.agents([(0.0, 0.0)]), near))[2].any()


# ------------------------------------------------------------------ boxes
def _box_geometry(frame: AgentFrame, xy, heading: float, length: float, width: float):
    """The box in pixels restricted to a window around the raster, computed on its own
    axes from centre, heading and size: a shapely polygon, or a segment or point where
    an extent is below 1e-9 px (the true box is within that of it)."""
    c = np.array([float(v) for v in _exact_pixel(frame, xy)])
    lin = frame.pixel_affine[:, :2]
    h = float(heading)
    axes = [
        lin @ np.array([math.cos(h), math.sin(h)]) * (float(length) / 2),
        lin @ np.array([-math.sin(h), math.cos(h)]) * (float(width) / 2),
    ]
    centre, extents = c.copy(), []
    for e in axes:
        n2 = float(e @ e)
        if n2 == 0:
            extents.append(np.zeros(2))
            continue
        mid = float((np.array([W / 2, H / 2]) - c) @ e) / n2  # the raster's centre
        reach = 400.0 / math.sqrt(n2)  # 400 px either way, far beyond the raster
        lo, hi = max(mid - reach, -1.0), min(mid + reach, 1.0)
        if lo > hi:
            return None
        centre = centre + e * ((lo + hi) / 2)
        extents.append(e * ((hi - lo) / 2))
    a, b = extents
    big_a, big_b = math.hypot(*a) > 1e-9, math.hypot(*b) > 1e-9
    if big_a and big_b:
        return shapely.Polygon([centre - a - b, centre + a - b, centre + a + b, centre - a + b])
    if big_a or big_b:
        e = a if big_a else b
        return shapely.LineString([centre - e, centre + e])
    return shapely.Point(centre)


@functools.cache
def _squares() -> np.ndarray:
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    return shapely.box(cols - 0.5, rows - 0.5, cols + 0.5, rows + 0.5)


def _covered(geom) -> np.ndarray:
    """Pixels whose square meets ``geom`` (the ``coverage`` fill rule), by shapely."""
    if geom is None:
        return np.zeros((H, W), bool)
    geom = shapely.clip_by_rect(geom, -1, -1, W, H)  # half a pixel beyond every square
    shapely.prepare(geom)
    return shapely.intersects(geom, _squares())


BIG_BOXES = [
    (1e6, 1e6),
    (1e6, 3.0),
    (3.0, 1e6),
    (1e30, 1e-30),
    (1e-30, 1e30),
    (0.0, 1e30),
    (1e30, 0.0),
    (1e30, 1e30),
    (3e38, 2.0),
    (2e7, 2e7),
]


def _big_box_scene(hand, rng: np.random.Generator, length: float, width: float, moving: bool):
    """The target, and one other agent whose box (``length`` x ``width``) has an edge
    (or its axis, for a thin box) through the raster at every step; the box moves from
    step to step if ``moving``."""
    target = rng.uniform(-500, 500, 2)
    heading = [float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(-np.pi, np.pi))]
    sc = hand.scene(
        hand.agents([tuple(target), (0.0, 0.0)], heading=heading, size=[(4, 2), (length, width)])
    )
    frame = AgentFrame.for_agent(sc, 0, G)
    along = np.array([math.cos(heading[1]), math.sin(heading[1])])
    across = np.array([-along[1], along[0]])
    for step in range(sc.agents.xy.shape[1]) if moving else [0]:
        pixel = rng.uniform(20, W - 20, 2)
        point = frame.to_world((pixel - np.asarray(G.target_pixel)) / G.pixels_per_metre)
        # The centre where an edge passes `point`, for sizes whose edges float32 can
        # place there; boxes larger than that cover the raster along that axis.
        if length < 1e8:
            point += along * max(length / 2 - 3.0, 0.0) * rng.choice([-1, 1])
        if width < 1e8:
            point += across * max(width / 2 - 2.0, 0.0) * rng.choice([-1, 1])
        sc.agents.xy[1, step:] = point
    return sc, frame


def _seed(size: tuple[float, float], moving: bool) -> int:
    return 2 * BIG_BOXES.index(size) + int(moving)


@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("size", BIG_BOXES, ids=lambda s: f"{s[0]:g}x{s[1]:g}")
def test_huge_boxes_cover_what_their_geometry_covers(hand, size, moving):
    """The ``coverage`` fill, every channel: exactly the squares the true box meets."""
    rng = np.random.default_rng(_seed(size, moving))
    sc, frame = _big_box_scene(hand, rng, *size, moving)
    got = hand.render(OtherAgentsLayer(), sc) > 0
    a = sc.agents
    for t in range(11):
        step = CURRENT - 10 + t
        if t == 0 or moving:
            want = _covered(_box_geometry(frame, a.xy[1, step], a.heading[1, step], *size))
        assert want.any()
        np.testing.assert_array_equal(got[t], want, err_msg=f"channel {t}")


@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("size", BIG_BOXES, ids=lambda s: f"{s[0]:g}x{s[1]:g}")
def test_huge_boxes_fill_their_geometry_with_opencv(hand, size, moving):
    """The ``opencv`` fill (reference preset), every channel: every pixel whose centre is
    a pixel inside the true box is set, none whose centre is 2 px outside (OpenCV draws
    a polygon's edges as 8-connected lines between corners rounded to whole pixels, up
    to about 1.5 px off the true edge); thin boxes draw their line with no gap."""
    rng = np.random.default_rng(_seed(size, moving))
    sc, frame = _big_box_scene(hand, rng, *size, moving)
    got = hand.render(OtherAgentsLayer(fill="opencv", box_size="current"), sc) > 0
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    a = sc.agents
    for t in range(11):
        step = CURRENT - 10 + t
        geom = _box_geometry(frame, a.xy[1, step], a.heading[1, step], *size)
        near = shapely.contains_xy(geom.buffer(2.0), cols, rows)
        assert not (got[t] & ~near).any(), f"channel {t}: pixels away from the box"
        if isinstance(geom, shapely.Polygon) and geom.buffer(-1.0).area > 0:
            deep = shapely.contains_xy(geom.buffer(-1.0), cols, rows)
            assert not (deep & ~got[t]).any(), f"channel {t}: pixels inside the box missing"
        else:  # a line: one pixel at least per step along its major axis in the raster
            x0, y0, x1, y1 = shapely.clip_by_rect(geom, 0, 0, W - 1, H - 1).bounds
            axis, lo, hi = (1, y0, y1) if y1 - y0 > x1 - x0 else (0, x0, x1)
            per_step = got[t].any(axis=axis)  # per column (x major) or per row
            assert per_step[math.ceil(lo) : math.floor(hi) + 1].all(), f"channel {t}: a gap"


def test_axis_aligned_huge_box_with_opencv_hand_computed(hand):
    """Target at the origin facing +x, a 1e6 m square whose corner region is in the
    raster: left edge x = 500030.3125 - 5e5 m -> column 56 + 30.3125 * 1.3125 =
    95.785 (1/512 px: 49042/512), top edge y = -500020.6875 + 5e5 -> row 84.86;
    OpenCV fills it as it fills the same rectangle ended 2000 px away."""
    sc = hand.scene(
        hand.agents([(0.0, 0.0), (500030.3125, -500020.6875)], size=[(4, 2), (1e6, 1e6)]),
    )
    got = hand.render(OtherAgentsLayer(fill="opencv", box_size="current"), sc)
    x0, y0 = int((56 + 30.3125 * 1.3125) * 512), int((112 - 20.6875 * 1.3125) * 512)
    rect = np.array([[x0, -2000 * 512], [2000 * 512, -2000 * 512], [2000 * 512, y0], [x0, y0]])
    want = np.zeros((H, W), np.uint8)
    cv2.fillPoly(want, [rect.astype(np.int32)], 255, cv2.LINE_8, 9)
    assert want[:84, 96:].all() and not want[:, :95].any() and not want[86:].any()
    for t in range(11):
        np.testing.assert_array_equal(got[t], want)


@pytest.mark.parametrize("fill", ["coverage", "opencv"])
def test_crossing_huge_boxes_fill_as_a_union(hand, fill):
    """Two 1e6 m x 4 m boxes crossing in the raster (and a third box on the crossing):
    no hole where they overlap (OpenCV fills overlapping polygons of one call even-odd)."""
    xy = [(0.0, 0.0), (20.0, 5.0), (20.0, 5.0), (20.0, 5.0)]
    size = [(4, 2), (1e6, 4.0), (1e6, 4.0), (3.0, 3.0)]
    sc = hand.scene(hand.agents(xy, heading=[0.0, 0.3, 0.3 + np.pi / 2, 0.0], size=size))
    got = hand.render(OtherAgentsLayer(fill=fill), sc)
    col, row = round(56 + 20 * 1.3125), round(112 + 5 * 1.3125)
    for t in range(11):
        assert (got[t, row - 2 : row + 3, col - 2 : col + 3] == 255).all()


@pytest.mark.parametrize("fill", ["coverage", "opencv"])
def test_far_and_every_huge_box(hand, fill):
    """Boxes 1e30 m away draw nothing; a scene where every box is 1e6 m fills every
    channel (and is cheap: see benchmarks/convert.py --huge-boxes)."""
    far = hand.scene(hand.agents([(0.0, 0.0), (1e30, 5.0), (-3e38, -3e38)], size=[(4, 2)] * 3))
    assert not hand.render(OtherAgentsLayer(fill=fill), far).any()
    rng = np.random.default_rng(8)
    xy = [tuple(v) for v in rng.uniform(-60, 60, (40, 2))]
    sc = hand.scene(hand.agents(xy, heading=list(rng.uniform(-3, 3, 40)), size=[(1e6, 1e6)] * 40))
    sc.agents.xy[:] += rng.normal(0, 1, sc.agents.xy.shape).astype(np.float32)  # moving
    for target in (0, 7):
        assert (hand.render(OtherAgentsLayer(fill=fill), sc, target) == 255).all()


def test_clip_boxes_keeps_every_point_near_the_raster():
    """Random boxes from a millimetre to 1e30 px: inside the rectangle, a point is in the
    clipped parallelogram exactly when it is in the box (to 1e-6 px), and the clipped
    corners are small numbers."""
    rng = np.random.default_rng(9)
    rect = (-2.5, -2.5, 225.5, 225.5)
    for _ in range(60):
        c = rng.uniform(-300, 500, 2)
        h = rng.uniform(-np.pi, np.pi)
        la, lb = 10.0 ** rng.uniform(-3, 30, 2)
        a = la * np.array([math.cos(h), math.sin(h)])
        b = lb * np.array([-math.sin(h), math.cos(h)])
        corners, keep, covers = clip_boxes(c[None], np.stack([a, b])[None], rect)
        pts = rng.uniform(-2.5, 225.5, (400, 2))
        u, v = (pts - c) @ a / (a @ a), (pts - c) @ b / (b @ b)
        in_box = (np.abs(u) <= 1) & (np.abs(v) <= 1)
        if not keep[0]:
            assert not in_box.any()
            continue
        assert np.abs(corners).max() < 1000
        poly = shapely.Polygon(corners[0])
        assert shapely.contains_xy(poly.buffer(1e-6), *pts[in_box].T).all()
        assert not shapely.contains_xy(poly.buffer(-1e-6), *pts[~in_box].T).any()
        if covers[0]:
            assert in_box.all()


def test_inside_checks_both_axes():
    pts = np.array([[0.0, 10.0], [5.0, 300.0]])
    assert inside(pts, (0.0, 0.0, 10.0, 400.0))
    assert not inside(pts, (0.0, 0.0, 10.0, 200.0))
    assert not inside(pts, (1.0, 0.0, 300.0, 300.0))
    assert inside(pts[:0], (0.0, 0.0, 0.0, 0.0))
