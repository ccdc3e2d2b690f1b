"""Geometry and built-in layers on hand-built scenes, checked against hand-computed pixels."""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np
import pytest
import shapely

from rasterkit.errors import LayerError
from rasterkit.frame import AgentFrame, Geometry
from rasterkit.layers import (
    OtherAgentsLayer,
    ReferenceRoadmapLayer,
    RoadmapLayer,
    TargetHistoryLayer,
    build_layer,
)
from rasterkit.presets import LayerSpec, RasterSpec, get_preset
from rasterkit.rasterize import Rasterizer
from rasterkit.scene import CURRENT, N_STEPS, TrafficLights

# ----------------------------------------------------- hand-built scenes (no WOMD parsing)
# (agents, roadgraph, scene and a layer drawn on one: the ``hand`` fixture, conftest.py)


def lights(entries: list[tuple[int, int]]) -> TrafficLights:
    """Traffic lights (lane id, state), valid at every step."""
    s = len(entries)
    return TrafficLights(
        state=np.tile(np.asarray([e[1] for e in entries], np.int64), (N_STEPS, 1)),
        lane_id=np.tile(np.asarray([e[0] for e in entries], np.int64), (N_STEPS, 1)),
        valid=np.ones((N_STEPS, s), bool),
        xy=np.zeros((N_STEPS, s, 2), np.float32),
    )


G = Geometry()
PPM = 1.3125


def coverage_mask(corners_px, shape):
    """Pixels whose square [i - 0.5, i + 0.5] x [j - 0.5, j + 0.5] meets the polygon
    ``corners_px`` (k, 2), decided by shapely one square at a time: the independent
    statement of the ``coverage`` fill rule."""
    mask = np.zeros(shape, bool)
    poly = shapely.Polygon(corners_px)
    x0, y0 = np.floor(corners_px.min(axis=0) - 1).astype(int)
    x1, y1 = np.ceil(corners_px.max(axis=0) + 1).astype(int)
    cols, rows = np.meshgrid(
        np.arange(max(x0, 0), min(x1, shape[1] - 1) + 1),
        np.arange(max(y0, 0), min(y1, shape[0] - 1) + 1),
    )
    cols, rows = cols.ravel(), rows.ravel()
    squares = shapely.box(cols - 0.5, rows - 0.5, cols + 0.5, rows + 0.5)
    hit = shapely.intersects(poly, squares)
    mask[rows[hit], cols[hit]] = True
    return mask


def _centroid(mask):
    rows, cols = np.nonzero(mask)
    return cols.mean(), rows.mean()


def test_frame_places_target_and_axes(hand):
    yaw = 0.7
    sc = hand.scene(hand.agents([(100.0, 50.0)], heading=[yaw]))
    f = AgentFrame.for_agent(sc, 0, G)
    # The target's own position is the target pixel.
    np.testing.assert_allclose(f.to_pixels(np.array([100.0, 50.0])), [56.0, 112.0], atol=1e-9)
    # 10 m along the heading -> 10 * ppm columns to the right; 10 m to the left -> down.
    ahead = np.array([100 + 10 * math.cos(yaw), 50 + 10 * math.sin(yaw)])
    left = np.array([100 - 10 * math.sin(yaw), 50 + 10 * math.cos(yaw)])
    np.testing.assert_allclose(f.to_pixels(ahead), [56 + 10 * PPM, 112], atol=1e-9)
    np.testing.assert_allclose(f.to_pixels(left), [56, 112 + 10 * PPM], atol=1e-9)
    pts = np.random.default_rng(0).uniform(-200, 200, (50, 2))
    np.testing.assert_allclose(f.to_world(f.to_local(pts)), pts, atol=1e-9)


def test_fixed_point_truncates_like_the_reference(hand):
    sc = hand.scene(hand.agents([(3.0, -2.0)], heading=[0.3]))
    f = AgentFrame.for_agent(sc, 0, G)
    pts = np.random.default_rng(1).uniform(-90, 90, (200, 2))
    expected = (f.to_pixels(pts) * 512).astype(np.int32)  # truncation towards zero
    got = f.to_fixed(pts)
    assert np.abs(got - expected).max() <= 1  # float rounding of the last 1/512 px only
    assert (got == expected).mean() > 0.95


def test_velocity_rotation_falls_back_to_heading_when_slow(hand):
    a = hand.agents([(0.0, 0.0)], heading=[0.5])
    a.velocity[0, CURRENT] = (0.0, 3.0)
    g = Geometry(rotation="velocity")
    assert AgentFrame.for_agent(hand.scene(a), 0, g).yaw == pytest.approx(math.pi / 2)
    a.velocity[0, CURRENT] = (0.01, 0.0)
    assert AgentFrame.for_agent(hand.scene(a), 0, g).yaw == pytest.approx(0.5)


def test_target_box_is_where_and_as_big_as_it_should_be(hand):
    sc = hand.scene(hand.agents([(10.0, 20.0)], heading=[1.1], size=[(8.0, 4.0)]))
    out = hand.render(TargetHistoryLayer(), sc)
    assert out.shape == (11, 224, 224)
    for t in range(11):
        mask = out[t] > 0
        rows, cols = np.nonzero(mask)
        # 8 m x 4 m aligned with the image axes: 10.5 x 5.25 px around (56, 112).
        assert cols.min() >= 56 - 5.25 - 1 and cols.max() <= 56 + 5.25 + 1
        assert rows.min() >= 112 - 2.625 - 1 and rows.max() <= 112 + 2.625 + 1
        assert abs(mask.sum() - 10.5 * 5.25) < 0.5 * 10.5 * 5.25
        assert set(np.unique(out[t])) == {0, 255}


def test_other_agents_positions_and_history_order(hand):
    a = hand.agents([(0.0, 0.0), (20.0, 0.0), (0.0, -15.0)], heading=[0.0, 0.0, 0.0])
    a.valid[2, :CURRENT] = False  # third agent only seen at the current step
    out = hand.render(OtherAgentsLayer(), hand.scene(a))
    ahead, right = (56 + 20 * PPM, 112), (56, 112 - 15 * PPM)  # 20 m ahead, 15 m to the right
    for t in range(11):
        mask = out[t] > 0
        c = _centroid(mask[:, 70:])
        assert abs(c[0] + 70 - ahead[0]) < 1 and abs(c[1] - ahead[1]) < 1
        upper = mask[:100]
        if t < 10:
            assert not upper.any()  # the third agent is invalid before the current step
        else:
            c = _centroid(upper)
            assert abs(c[0] - right[0]) < 1 and abs(c[1] - right[1]) < 1
    assert not (hand.render(TargetHistoryLayer(), hand.scene(a))[:, :, 100:] > 0).any()


@pytest.mark.parametrize("fill", ["coverage", "opencv"])
def test_overlapping_boxes_fill_as_a_union_without_holes(hand, fill):
    # Two boxes crossing each other: a single even-odd fill would leave the overlap empty.
    a = hand.agents(
        [(0.0, 0.0), (30.0, 0.0), (30.0, 0.0)],
        heading=[0.0, 0.3, 1.2],
        size=[(4, 2), (10, 3), (10, 3)],
    )
    out = hand.render(OtherAgentsLayer(fill=fill), hand.scene(a))
    centre = (round(56 + 30 * PPM), 112)
    assert out[10, centre[1], centre[0]] == 255
    f = AgentFrame.for_agent(hand.scene(a), 0, G)
    expected = np.zeros((224, 224), np.uint8)
    for k in (1, 2):
        c, s = math.cos(a.heading[k, 0]), math.sin(a.heading[k, 0])
        hl, hw = a.length[k, 0] / 2, a.width[k, 0] / 2
        corners = np.array(
            [
                (30 + c * x - s * y, s * x + c * y)
                for x, y in ((-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw))
            ]
        )
        if fill == "opencv":
            cv2.fillPoly(expected, [f.to_fixed(corners)], 255, cv2.LINE_8, 9)
        else:
            expected[coverage_mask(f.to_pixels(corners), expected.shape)] = 255
    np.testing.assert_array_equal(out[10], expected)


def test_reference_quirks_and_default_fixes_for_agents(hand):
    a = hand.agents(
        [(0.0, 0.0), (20.0, 0.0), (-20.0, 0.0)], ids=[5, 0, 7], size=[(4, 2), (4, 2), (6, 3)]
    )
    a.valid[2, CURRENT:] = False  # seen in the past only: size -1 at the current step
    a.length[2, CURRENT:] = -1
    a.width[2, CURRENT:] = -1
    sc = hand.scene(a)
    spec_ref, spec_def = get_preset("motioncnn-reference"), get_preset("motioncnn")
    ref = Rasterizer(spec_ref).render(sc, Rasterizer(spec_ref).frames(sc, [0]))[0]
    new = Rasterizer(spec_def).render(sc, Rasterizer(spec_def).frames(sc, [0]))[0]
    id0_cols = slice(round(56 + 20 * PPM) - 4, round(56 + 20 * PPM) + 5)
    assert not ref[14:25, :, id0_cols].any()  # id 0 never drawn by the reference
    assert new[14:25, 105:120, id0_cols].any()  # drawn by the default
    past_cols = slice(0, 56 - 10)
    ref_area = (ref[14, :, past_cols] > 0).sum()
    new_area = (new[14, :, past_cols] > 0).sum()
    assert 0 < ref_area <= 9  # a 1 m x 1 m square: 1.3 px, at most 3 x 3 pixels touched
    assert 6 * 3 * PPM**2 <= new_area <= (6 * PPM + 2) * (3 * PPM + 2)  # its own 6 m x 3 m


def _map_scene(hand, **kw):
    lane = (10, 2, [(-30.0, 5.0), (0.0, 5.0), (40.0, 5.0)])
    line = (11, 7, [(-30.0, -5.0), (40.0, -5.0)])
    stop = (12, 17, [(20.0, 20.0)])
    crosswalk = (13, 18, [(-10.0, -30.0), (10.0, -30.0), (10.0, -20.0), (-10.0, -20.0)])
    rg = hand.roadgraph([lane, line, stop, crosswalk])
    return hand.scene(hand.agents([(0.0, 0.0)]), rg, lights(kw.get("lights", [])))


def _row(metres_left):
    return round(112 + metres_left * PPM)


def test_reference_map_colours(hand):
    out = hand.render(ReferenceRoadmapLayer(), _map_scene(hand))
    lane_value = int(np.uint8(1 + 2 * 254 / 20))  # linspace(1, 255, 21)[2] as uint8
    line_value = int(np.uint8(1 + 7 * 254 / 20))
    lane = out[:, _row(5)]
    drawn = lane[0] != 255
    assert drawn.sum() > 50
    assert (
        set(lane[0][drawn]) == {lane_value}
        and not lane[1][drawn].any()
        and not lane[2][drawn].any()
    )
    assert set(out[0, _row(-5)][out[0, _row(-5)] != 255]) == {line_value}
    # The stop sign (one point) draws nothing; the crosswalk stays open (no closing edge).
    assert (out[:, _row(20) - 3 : _row(20) + 4, 56 + 23 : 56 + 30] == 255).all()
    closing_edge = out[0, _row(-25), round(56 - 10 * PPM)]
    assert closing_edge == 255


def test_reference_traffic_light_priority(hand):
    out = hand.render(ReferenceRoadmapLayer(), _map_scene(hand, lights=[(10, 6), (10, 4)]))
    lane = out[:, _row(5)]
    drawn = (lane != 255).any(axis=0)
    assert (lane[:, drawn].T == (255, 0, 0)).all()  # red wins over green
    out = hand.render(ReferenceRoadmapLayer(), _map_scene(hand, lights=[(10, 6), (10, 0)]))
    lane = out[:, _row(5)]
    drawn = (lane != 255).any(axis=0)
    assert (lane[:, drawn].T == (0, 255, 0)).all()  # unknown state changes nothing


def test_semantic_map_separates_information(hand):
    out = hand.render(RoadmapLayer(), _map_scene(hand, lights=[(10, 4)]))
    assert RoadmapLayer().background == (0, 0, 0)
    lanes, bounds, control = out
    assert lanes[_row(5)].any() and not lanes[_row(-5)].any()
    assert bounds[_row(-5)].any() and not bounds[_row(5)].any()
    # The red light shows in the control channel, distinct from the background.
    red = control[_row(5)]
    assert red.max() == 255 and red.any()
    green = hand.render(RoadmapLayer(), _map_scene(hand, lights=[(10, 6)]))[2, _row(5)]
    assert green.max() not in (0, 255)
    # Stop sign: a filled disk; crosswalk: a closed polygon.
    assert (control[_row(20) - 1 : _row(20) + 2, round(56 + 20 * PPM)] > 0).all()
    assert control[_row(-25), round(56 - 10 * PPM) - 1 : round(56 - 10 * PPM) + 2].any()


def test_empty_roadgraph_leaves_background(hand):
    sc = hand.scene(hand.agents([(0.0, 0.0)]))
    for layer, bg in ((RoadmapLayer(), 0), (ReferenceRoadmapLayer(), 255)):
        out = hand.render(layer, sc)
        assert (out == bg).all()


def test_the_two_map_layers_name_their_channels_and_background():
    semantic, reference = build_layer("roadmap"), build_layer("roadmap_reference")
    assert type(semantic) is RoadmapLayer and type(reference) is ReferenceRoadmapLayer
    assert semantic.channel_names == ("map_lanes", "map_boundaries", "map_control")
    assert reference.channel_names == ("map_r", "map_g", "map_b")
    assert (semantic.background, reference.background) == ((0, 0, 0), (255, 255, 255))
    assert reference.config()["params"] == {}  # the reference renderer takes none
    with pytest.raises(LayerError, match="no parameter 'simplify_tolerance'"):
        build_layer("roadmap_reference", {"simplify_tolerance": "0.1"})
    # The reference renderer is no longer a style of the semantic layer.
    with pytest.raises(ValueError, match="roadmap_reference"):
        RoadmapLayer(style="reference")


def test_older_specs_read_the_reference_style_as_the_reference_layer():
    """Stores written before roadmap_reference existed record the authors' map as the
    roadmap layer with style=reference; reading such a spec builds the new layer."""
    old_entry = {
        "layer": "roadmap",
        "name": "roadmap",
        "class": "rasterkit.layers.roadmap:RoadmapLayer",
        "channels": ["map_r", "map_g", "map_b"],
        "params": {"style": "reference", "stop_sign_radius": 1.5, "simplify_tolerance": 0.05},
    }
    assert LayerSpec.from_dict(old_entry) == LayerSpec("roadmap_reference")
    semantic_entry = {**old_entry, "params": {**old_entry["params"], "style": "semantic"}}
    assert LayerSpec.from_dict(semantic_entry) == LayerSpec("roadmap", semantic_entry["params"])
    # A whole spec as an older motioncnn-reference store records it.
    today = get_preset("motioncnn-reference").to_dict()
    stored = {**today, "layers": [old_entry, *today["layers"][1:]]}
    spec = RasterSpec.from_dict(stored)
    assert spec.layers[0] == LayerSpec("roadmap_reference")
    assert type(spec.build_layers()[0]) is ReferenceRoadmapLayer
    assert spec.to_dict() == today


def test_pictures_know_the_map_background_of_old_and_new_specs():
    from rasterkit.viz import map_background

    reference = get_preset("motioncnn-reference").to_dict()
    assert map_background(reference) == [255, 255, 255]
    assert map_background(get_preset("motioncnn").to_dict()) == [0, 0, 0]
    old = {**reference["layers"][0], "layer": "roadmap", "name": "roadmap"}
    old["params"] = {"style": "reference"}
    assert map_background({"layers": [old]}) == [255, 255, 255]
    assert map_background({"layers": []}) is None


def test_layer_parameters_are_validated():
    with pytest.raises(ValueError):
        TargetHistoryLayer(n_steps=12)
    with pytest.raises(ValueError):
        RoadmapLayer(style="fancy")
    assert len(OtherAgentsLayer(n_steps=5).channel_names) == 5


def _naive_agent_masks(sc, target, box_size, min_id, fill, others, prepared_corners):
    """Box masks drawn one box at a time, straight from the scene (the obvious slow way):
    OpenCV for the ``opencv`` fill, shapely's square-meets-box test for ``coverage``.

    Corners are computed here and checked against the layer's to 1 µm; the layer's own
    are drawn, so that float rounding in the last 1/512 px cannot flip a pixel.
    """
    a = sc.agents
    frame = AgentFrame.for_agent(sc, target, G)
    out = np.zeros((11, 224, 224), np.uint8)
    for k in range(len(a)):
        if (k != target) != others or (min_id is not None and a.id[k] < min_id):
            continue
        for t in range(11):
            step = CURRENT - 10 + t
            if not a.valid[k, step]:
                continue
            size_step = CURRENT if box_size == "current" else step
            hl, hw = float(a.length[k, size_step]) / 2, float(a.width[k, size_step]) / 2
            c, s = math.cos(a.heading[k, step]), math.sin(a.heading[k, step])
            x, y = (float(v) for v in a.xy[k, step])
            box = [(-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw)]
            corners = np.array([(x + c * u - s * v, y + s * u + c * v) for u, v in box])
            np.testing.assert_allclose(prepared_corners[k, t], corners, atol=1e-6)
            if fill == "opencv":
                fixed = frame.to_fixed(prepared_corners[k, t])
                cv2.fillPoly(out[t], [fixed], 255, cv2.LINE_8, 9)
            else:
                out[t][coverage_mask(frame.to_pixels(prepared_corners[k, t]), (224, 224))] = 255
    return out


@pytest.mark.parametrize(
    "box_size,min_id,fill",
    [("step", None, "coverage"), ("step", None, "opencv"), ("current", 1, "opencv")],
)
def test_fast_agent_layers_equal_naive_drawing(hand, box_size, min_id, fill):
    from rasterkit.womd import make_features
    from rasterkit.womd.tf_example import scene_from_features

    sc = scene_from_features(make_features(11))
    # Make some agents parked (identical boxes at every step) and some overlapping.
    sc.agents.xy[:5, :11] = sc.agents.xy[:5, 10:11]
    sc.agents.heading[:5, :11] = sc.agents.heading[:5, 10:11]
    sc.agents.xy[5, :11] = sc.agents.xy[6, :11] + 0.5
    params = {"box_size": box_size, "min_id": min_id, "fill": fill}
    prepared = OtherAgentsLayer(**params).prepare(sc)
    if fill == "opencv":
        assert prepared.static.sum() >= 3 and prepared.groups.any()  # both fast paths run
    for target in np.flatnonzero(sc.agents.valid[:, CURRENT])[:6]:
        for layer, others in (
            (OtherAgentsLayer(**params), True),
            (TargetHistoryLayer(**params), False),
        ):
            got = hand.render(layer, sc, int(target))
            corners = layer.prepare(sc).corners
            want = _naive_agent_masks(sc, int(target), box_size, min_id, fill, others, corners)
            np.testing.assert_array_equal(got, want, err_msg=f"{layer.name} target {target}")


def _random_boxes(rng, n, scale):
    """n random rectangles (n, 4, 2) in pixel coordinates, corners in either cyclic order."""
    centre = rng.uniform(-10, 50, (n, 2))
    half = rng.uniform(0.05, 1, (n, 2)) * scale
    yaw = rng.uniform(-np.pi, np.pi, n)
    unit = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    local = unit[None] * half[:, None]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    boxes = np.stack(
        [local[..., 0] * c - local[..., 1] * s, local[..., 0] * s + local[..., 1] * c], -1
    )
    boxes += centre[:, None]
    flip = rng.random(n) < 0.5
    boxes[flip] = boxes[flip, ::-1]
    return boxes


@pytest.mark.parametrize(
    "scale", [0.3, 3.0, 30.0]
)  # below a pixel, car-sized, larger than the image
def test_fill_parallelograms_sets_exactly_the_pixels_each_box_touches(scale):
    from rasterkit.layers.draw import fill_parallelograms

    rng = np.random.default_rng(int(scale * 10))
    boxes = _random_boxes(rng, 60, scale)
    boxes[0] = [[3.2, 5.1], [9.7, 5.1], [9.7, 7.4], [3.2, 7.4]]  # axis-aligned
    channel = rng.integers(0, 3, len(boxes))
    got = np.zeros((3, 37, 41), np.uint8)
    fill_parallelograms(got, boxes, channel, 200)
    want = np.zeros_like(got)
    for box, ch in zip(boxes, channel):
        want[ch][coverage_mask(box, want.shape[1:])] = 200
    np.testing.assert_array_equal(got, want)
    if scale < 1:  # every tiny box inside the image still shows
        inside = ((boxes >= 0) & (boxes <= [40, 36])).all(axis=(1, 2))
        for box, ch in zip(boxes[inside], channel[inside]):
            col, row = np.floor(box.mean(axis=0) + 0.5).astype(int)
            assert got[ch, row, col] == 200


def test_kernels_compile_without_a_writable_cache(monkeypatch):
    import numba.core.caching

    from rasterkit.layers import draw

    monkeypatch.setattr(numba.core.caching.CacheImpl, "_locator_classes", [])
    draw._compiled.cache_clear()
    try:
        out = np.zeros((1, 4, 4), np.uint8)
        box = np.array([[[0.2, 0.2], [1.8, 0.2], [1.8, 0.8], [0.2, 0.8]]])
        draw.fill_parallelograms(out, box, np.array([0]), 9)
        assert out[0, :2, :3].tolist() == [[9, 9, 9], [9, 9, 9]] and out.sum() == 6 * 9
    finally:
        draw._compiled.cache_clear()  # later tests load the cached kernels again


def test_fill_parallelograms_rejects_bad_input():
    from rasterkit.layers.draw import fill_parallelograms

    out = np.zeros((2, 8, 8), np.uint8)
    box = np.array([[[1.0, 1.0], [3.0, 1.0], [3.0, 2.0], [1.0, 2.0]]])
    with pytest.raises(ValueError, match="channel"):
        fill_parallelograms(out, box, np.array([2]), 255)
    with pytest.raises(ValueError, match="finite"):
        fill_parallelograms(out, np.where(box == 3.0, np.nan, box), np.array([0]), 255)
    with pytest.raises(ValueError, match="uint8"):
        fill_parallelograms(out.astype(np.int16), box, np.array([0]), 255)
    with pytest.raises(ValueError, match="value"):
        fill_parallelograms(out, box, np.array([0]), 256)
    fill_parallelograms(out, box[:0], np.array([], int), 255)
    assert not out.any()


def _random_polylines(rng, n, lo, hi):
    lengths = rng.integers(1, 6, n)
    points = rng.uniform(lo, hi, (int(lengths.sum()), 2))
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    return points, offsets


def test_draw_polylines_sets_one_pixel_per_step_on_the_true_line():
    from rasterkit.layers.draw import draw_polylines

    rng = np.random.default_rng(5)
    points, offsets = _random_polylines(rng, 40, 0, 40)
    for k in range(len(offsets) - 1):
        got = np.zeros((41, 41), np.uint8)
        draw_polylines(got, points, offsets, np.array([k]), np.full(40, 7), closed=False)
        want = np.zeros_like(got)
        line = points[offsets[k] : offsets[k + 1]]
        if len(line) == 1:
            col, row = np.floor(line[0] + 0.5).astype(int)
            want[row, col] = 7
        for (x0, y0), (x1, y1) in itertools.pairwise(line):
            # Along the major axis, every pixel centre from the rounded start to the
            # rounded end, with the minor coordinate of the true line rounded.
            major, a, b, da, db = (0, x0, y0, x1 - x0, y1 - y0)
            if abs(y1 - y0) > abs(x1 - x0):
                major, a, b, da, db = (1, y0, x0, y1 - y0, x1 - x0)
            ends = np.floor(np.array([a, a + da]) + 0.5).astype(int)
            steps = np.arange(ends.min(), ends.max() + 1)
            minor = np.floor(b + (steps - a) * (db / da if da else 0.0) + 0.5).astype(int)
            cols, rows = (steps, minor) if major == 0 else (minor, steps)
            want[rows, cols] = 7
        np.testing.assert_array_equal(got, want, err_msg=f"polyline {k}")


def test_draw_polylines_stays_within_a_pixel_of_opencv():
    from rasterkit.layers.draw import draw_polylines

    rng = np.random.default_rng(6)
    points, offsets = _random_polylines(rng, 60, 5, 95)
    kernel = np.ones((3, 3), np.uint8)
    for closed in (False, True):
        for k in range(len(offsets) - 1):
            ours = np.zeros((100, 100), np.uint8)
            draw_polylines(ours, points, offsets, np.array([k]), np.full(60, 1), closed)
            theirs = np.zeros_like(ours)
            line = (points[offsets[k] : offsets[k + 1]] * 512).astype(np.int32)
            if len(line) == 1:  # OpenCV draws nothing for one point; we draw its pixel
                assert ours.sum() == 1
                continue
            cv2.polylines(theirs, [line], closed, 1, 1, cv2.LINE_8, 9)
            assert not (ours & ~cv2.dilate(theirs, kernel)).any(), k  # ours near theirs
            assert not (theirs & ~cv2.dilate(ours, kernel)).any(), k  # theirs near ours
            if len(line) == 2:  # one segment: as many pixels (one per major-axis step)
                assert abs(int(ours.sum()) - int(theirs.sum())) <= 1, k


def test_draw_polylines_clips_order_and_closes():
    from rasterkit.layers.draw import draw_polylines

    rng = np.random.default_rng(7)
    points, offsets = _random_polylines(rng, 30, -30, 70)  # many cross the border
    order, values = np.arange(30), rng.integers(1, 256, 30)
    small = np.zeros((40, 40), np.uint8)
    draw_polylines(small, points, offsets, order, values, closed=True)
    big = np.zeros((200, 200), np.uint8)  # the same picture on a canvas holding it all
    draw_polylines(big, points + 100, offsets, order, values, closed=True)
    np.testing.assert_array_equal(small, big[100:140, 100:140])
    assert small.any()

    cross = np.array([[2.0, 5.0], [8.0, 5.0], [5.0, 2.0], [5.0, 8.0]])
    two, both = np.array([0, 2, 4]), np.array([100, 200])
    img = np.zeros((10, 10), np.uint8)
    draw_polylines(img, cross, two, np.array([0, 1]), both, closed=False)
    assert img[5, 5] == 200  # drawn later, on top
    draw_polylines(img, cross, two, np.array([1, 0]), both, closed=False)
    assert img[5, 5] == 100
    square = np.array([[1.0, 1.0], [6.0, 1.0], [6.0, 6.0], [1.0, 6.0]])
    img[:] = 0
    draw_polylines(img, square, np.array([0, 4]), np.array([0]), np.array([9]), closed=False)
    assert not img[2:6, 1].any()  # the open polyline has no left edge
    draw_polylines(img, square, np.array([0, 4]), np.array([0]), np.array([9]), closed=True)
    assert (img[1:7, 1] == 9).all()
    with pytest.raises(ValueError, match="values"):
        draw_polylines(img, square, np.array([0, 4]), np.array([0]), np.array([256]), True)
    with pytest.raises(ValueError, match="order"):
        draw_polylines(img, square, np.array([0, 4]), np.array([1]), np.array([9]), True)
    with pytest.raises(ValueError, match="finite"):
        bad = np.where(square == 6.0, np.inf, square)
        draw_polylines(img, bad, np.array([0, 4]), np.array([0]), np.array([9]), True)


def test_simplified_polylines_stay_within_tolerance():
    from rasterkit.layers.draw import simplify_polylines

    rng = np.random.default_rng(4)
    t = np.linspace(0, 60, 121)
    curve = np.stack([t, 8 * np.sin(t / 9)], axis=1) + 100  # a lane sampled every 0.5 m
    lines = [curve, curve[:2] + 5, np.array([[1.0, 2.0]]), rng.uniform(0, 50, (40, 2))]
    points = np.concatenate(lines)
    offsets = np.concatenate([[0], np.cumsum([len(x) for x in lines])])
    new_points, new_offsets = simplify_polylines(points, offsets, 0.05)
    assert len(new_offsets) == len(offsets)
    assert len(new_points) < len(points) / 2
    for k, line in enumerate(lines):
        simple = new_points[new_offsets[k] : new_offsets[k + 1]]
        np.testing.assert_allclose(simple[[0, -1]], line[[0, -1]], atol=1e-4)  # ends kept
        # Every original point lies within the tolerance of the simplified polyline.
        a, b = simple[:-1], simple[1:]
        d = b - a
        for p in line:
            if len(simple) == 1:
                dist = np.hypot(*(p - simple[0]))
            else:
                u = np.clip(((p - a) * d).sum(1) / np.maximum((d * d).sum(1), 1e-12), 0, 1)
                dist = np.hypot(*(a + u[:, None] * d - p).T).min()
            assert dist <= 0.05 + 1e-4
