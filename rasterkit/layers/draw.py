"""Drawing primitives shared by the built-in layers.

Two kinds: compiled kernels (numba loops on float pixel coordinates, compiled on
first use or by :func:`warm_up` and cached on disk) for the default preset's box
fill (:func:`fill_parallelograms`), map lines (:func:`draw_polylines`) and polyline
simplification (:func:`simplify_polylines`); and the OpenCV calls on fixed-point
coordinates that the reference renderer uses (:func:`fill_boxes`,
:func:`draw_polylines_runs`), with the culling and overlap grouping both need.
Why the kernels replace OpenCV on the default path: see docs/performance.md.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence

import cv2
import numpy as np

from rasterkit.jit import jit


def cull_boxes(boxes: np.ndarray, bounds: tuple[int, int, int, int]) -> np.ndarray:
    """Mask of quads (n, 4, 2) whose axis-aligned bounds meet ``bounds`` (x0, y0, x1, y1)."""
    x, y = boxes[:, :, 0], boxes[:, :, 1]
    x_lo = np.minimum(np.minimum(x[:, 0], x[:, 1]), np.minimum(x[:, 2], x[:, 3]))
    x_hi = np.maximum(np.maximum(x[:, 0], x[:, 1]), np.maximum(x[:, 2], x[:, 3]))
    y_lo = np.minimum(np.minimum(y[:, 0], y[:, 1]), np.minimum(y[:, 2], y[:, 3]))
    y_hi = np.maximum(np.maximum(y[:, 0], y[:, 1]), np.maximum(y[:, 2], y[:, 3]))
    x0, y0, x1, y1 = bounds
    return (x_hi >= x0) & (x_lo <= x1) & (y_hi >= y0) & (y_lo <= y1)


def fill_boxes(
    img: np.ndarray, boxes: np.ndarray, value: int, shift: int, groups: np.ndarray
) -> None:
    """Fill each convex polygon of ``boxes`` (n, k, 2) int32 with ``value``, as separate fills.

    One ``cv2.fillPoly`` call with several polygons pairs edges per scan line
    (even-odd), so overlapping polygons would leave holes, while disjoint ones give
    exactly their union. ``groups`` (n,) puts polygons that overlap into different
    groups (see :func:`overlap_groups`); each group is one call.
    """
    if len(boxes) == 0:
        return
    top = int(groups.max())
    if top == 0:
        cv2.fillPoly(img, boxes, value, lineType=cv2.LINE_8, shift=shift)
        return
    for g in range(top + 1):
        group = boxes[groups == g]
        if len(group):
            cv2.fillPoly(img, group, value, lineType=cv2.LINE_8, shift=shift)


def fill_parallelograms(
    out: np.ndarray, boxes: np.ndarray, channel: np.ndarray, value: int
) -> None:
    """Set to ``value`` every pixel of ``out[channel[k]]`` whose square meets box ``k``.

    ``out`` is (T, H, W) uint8; ``boxes`` (n, 4, 2) holds parallelograms (agent boxes)
    in float pixel coordinates (column, row), corners in either cyclic order;
    ``channel`` (n,) says which of the T images each box goes to. Pixel (i, j) is the
    square [i - 0.5, i + 0.5) x [j - 0.5, j + 0.5) around its centre (i, j), so a box
    sets every pixel it touches: boxes smaller than a pixel still show, and the
    result is the union of the boxes whatever their order or overlap. Boxes are
    clipped to their own image. A compiled scan-line loop (numba, compiled on first
    use and cached on disk), much cheaper per box than OpenCV ``fillPoly`` (see
    docs/performance.md).
    """
    if out.ndim != 3 or out.dtype != np.uint8:
        raise ValueError("out must be a (T, H, W) uint8 array")
    if not 0 <= value <= 255:
        raise ValueError("value must be in 0..255")
    boxes = np.ascontiguousarray(boxes, dtype=np.float64)
    channel = np.ascontiguousarray(channel, dtype=np.int64)
    if boxes.ndim != 3 or boxes.shape[1:] != (4, 2) or channel.shape != boxes.shape[:1]:
        raise ValueError("boxes must be (n, 4, 2) and channel (n,)")
    # The loop checks channels and corners itself (cheaper than numpy here).
    _compiled("fill")(out, boxes, channel, np.uint8(value))


def warm_up() -> None:
    """Compile the JIT kernels now (or load them from numba's disk cache), rather than
    on first use: worker processes forked afterwards inherit them."""
    for name in _KERNELS:
        _compiled(name)


@functools.cache
def _compiled(name: str) -> Callable[..., None]:
    loop, signature = _KERNELS[name]
    # An explicit signature compiles (or loads from the cache) here, not at the first call.
    return jit(loop, signature=signature)


def _fill_parallelograms_loop(
    out: np.ndarray, boxes: np.ndarray, channel: np.ndarray, value: np.uint8
) -> None:
    # Per box: the leftmost corner L, the opposite (rightmost) corner R, and their
    # common neighbours, the top T and bottom B corners. The left boundary x(y) runs
    # L-T above L and L-B below it, and is convex, so its minimum over a row's band
    # [lo, hi] is at y = clamp(y_L, lo, hi); likewise the right boundary's maximum.
    height, width = out.shape[1], out.shape[2]
    for b in range(boxes.shape[0]):
        q = boxes[b]
        if channel[b] < 0 or channel[b] >= out.shape[0]:
            raise ValueError("channel must index the images of out")
        for v in range(4):
            if not (math.isfinite(q[v, 0]) and math.isfinite(q[v, 1])):
                raise ValueError("boxes must be finite")
        left = 0
        for v in range(1, 4):
            if q[v, 0] < q[left, 0]:
                left = v
        right, top, bottom = (left + 2) % 4, (left + 1) % 4, (left + 3) % 4
        if q[top, 1] > q[bottom, 1]:
            top, bottom = bottom, top
        xl, yl, xr, yr = q[left, 0], q[left, 1], q[right, 0], q[right, 1]
        xt, yt, xb, yb = q[top, 0], q[top, 1], q[bottom, 0], q[bottom, 1]
        k_lt = (xt - xl) / (yt - yl) if yt != yl else 0.0
        k_lb = (xb - xl) / (yb - yl) if yb != yl else 0.0
        k_rt = (xt - xr) / (yt - yr) if yt != yr else 0.0
        k_rb = (xb - xr) / (yb - yr) if yb != yr else 0.0
        # Rows whose band [j - 0.5, j + 0.5) meets [yt, yb], clamped before rounding.
        row0 = math.floor(min(max(yt + 0.5, 0.0), height))
        row1 = math.floor(min(max(yb + 0.5, -1.0), height - 0.5))
        image = out[channel[b]]
        for j in range(row0, row1 + 1):
            lo, hi = max(j - 0.5, yt), min(j + 0.5, yb)
            y = min(max(yl, lo), hi)
            x_min = xl + (y - yl) * (k_lt if y < yl else k_lb)
            y = min(max(yr, lo), hi)
            x_max = xr + (y - yr) * (k_rt if y < yr else k_rb)
            col0 = math.floor(min(max(x_min + 0.5, 0.0), width))
            col1 = math.floor(min(max(x_max + 0.5, -1.0), width - 0.5))
            for i in range(col0, col1 + 1):
                image[j, i] = value


def overlap_groups(polys: np.ndarray, valid: np.ndarray, margin: float) -> np.ndarray:
    """Drawing groups (n, T) int16 of convex polygons ``polys`` (n, T, k, 2): no two
    polygons of one step that overlap share a group.

    Most polygons overlap nothing and are in group 0; the rest are coloured
    greedily (typically 2-3 groups), so a step needs as many fill calls as groups.
    """
    groups = np.zeros(valid.shape, np.int16)
    pairs = overlapping_pairs(polys, valid, margin)
    if not pairs:
        return groups
    neighbours: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for a, b in pairs:
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    for node in sorted(neighbours):
        taken = {int(groups[n]) for n in neighbours[node] if n < node}
        groups[node] = next(g for g in range(len(taken) + 1) if g not in taken)
    return groups


def overlapping_pairs(
    polys: np.ndarray, valid: np.ndarray, margin: float
) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Pairs ((agent, step), (agent, step)) of convex polygons ``polys`` (n, T, k, 2)
    of the same step that overlap (within ``margin``).

    Only polygons with ``valid`` (n, T) count. A sweep over x-sorted bounds finds
    candidate pairs; the separating-axis test on the polygons' edge normals settles
    them, with ``margin`` (in the polygons' units) of slack so that rounding never
    hides an overlap. Degenerate edges never separate, which errs towards
    "overlapping" (drawn in separate calls: always correct, only slower).
    """
    agent, step = np.nonzero(valid)
    if len(agent) < 2:
        return []
    p = polys[agent, step].astype(np.float64)  # (m, k, 2)
    lo, hi = _corner_min(p) - margin, _corner_max(p) + margin
    # Sort by (step, xmin); each polygon's candidates follow it while xmin <= its xmax.
    span = float(hi[:, 0].max() - lo[:, 0].min()) + 1.0
    key = step * span + (lo[:, 0] - lo[:, 0].min())
    order = np.argsort(key, kind="stable")
    key, p, lo, hi = key[order], p[order], lo[order], hi[order]
    stop = np.searchsorted(key, step[order] * span + (hi[:, 0] - lo[:, 0].min()), side="right")
    count = np.maximum(stop - np.arange(len(key)) - 1, 0)
    i = np.repeat(np.arange(len(key)), count)
    j = i + 1 + (np.arange(len(i)) - np.repeat(np.cumsum(count) - count, count))
    keep = (lo[i, 1] <= hi[j, 1]) & (lo[j, 1] <= hi[i, 1])
    i, j = i[keep], j[keep]
    if len(i) == 0:
        return []
    axes = []
    for q in (p[i], p[j]):
        edges = np.roll(q, -1, axis=1) - q
        axes.append(np.stack([-edges[..., 1], edges[..., 0]], axis=-1))
    axes = np.concatenate(axes, axis=1)  # (m, 2k, 2)
    proj_i = axes @ p[i].transpose(0, 2, 1)  # (m, 2k, k): every axis, every corner
    proj_j = axes @ p[j].transpose(0, 2, 1)
    slack = np.sqrt((axes * axes).sum(-1)) * margin
    separated = _corner_max(proj_i, -1) + slack < _corner_min(proj_j, -1)
    separated |= _corner_max(proj_j, -1) + slack < _corner_min(proj_i, -1)
    hit = ~separated.any(axis=1)
    a, t = agent[order].tolist(), step[order].tolist()
    return [((a[x], t[x]), (a[y], t[y])) for x, y in zip(i[hit].tolist(), j[hit].tolist())]


def _corner_min(a: np.ndarray, axis: int = 1) -> np.ndarray:
    """Minimum over a short axis (polygon corners) without numpy's slow small-axis reduce."""
    return np.minimum.reduce([np.take(a, k, axis=axis) for k in range(a.shape[axis])])


def _corner_max(a: np.ndarray, axis: int = 1) -> np.ndarray:
    """Maximum over a short axis (polygon corners); see :func:`_corner_min`."""
    return np.maximum.reduce([np.take(a, k, axis=axis) for k in range(a.shape[axis])])


def draw_polylines_runs(
    img: np.ndarray,
    points: np.ndarray,
    offsets: Sequence[int],
    order: np.ndarray,
    values: np.ndarray,
    closed: bool,
    shift: int,
) -> None:
    """Draw polylines ``order`` (indices into ``offsets``) in that order, each in its value.

    ``offsets`` (L + 1) delimit the polylines in ``points``; a list slices faster
    than an array.

    ``values`` holds one value (L,) or one colour (L, channels) per polyline.
    Consecutive polylines of equal value go to OpenCV in one call, which draws them
    in order, so the result equals drawing them one at a time.
    """
    if len(order) == 0:
        return
    vals = values[order]
    change = vals[1:] != vals[:-1]
    if change.ndim > 1:
        change = change.any(axis=1)
    breaks = np.flatnonzero(change) + 1
    starts = np.concatenate(([0], breaks)).tolist()
    ends = np.concatenate((breaks, [len(order)])).tolist()
    for s, e in zip(starts, ends):
        lines = [points[offsets[i] : offsets[i + 1]] for i in order[s:e].tolist()]
        colour = vals[s].tolist() if vals.ndim > 1 else int(vals[s])
        cv2.polylines(img, lines, closed, colour, thickness=1, lineType=cv2.LINE_8, shift=shift)


def draw_polylines(
    img: np.ndarray,
    points: np.ndarray,
    offsets: np.ndarray,
    order: np.ndarray,
    values: np.ndarray,
    closed: bool,
) -> None:
    """Draw polylines ``order`` (indices into ``offsets``) into ``img`` (H, W) uint8, in
    that order, polyline ``i`` in ``values[i]``: later ones overwrite earlier ones.

    ``points`` (P, 2) are float pixel coordinates (column, row), ``offsets`` (L + 1)
    delimit the polylines; ``closed`` adds each polyline's closing segment. Lines are
    one pixel wide and 8-connected: along a segment's major axis, one pixel per
    column (or row) from its rounded start to its rounded end, the pixel nearest the
    true line there (sub-pixel endpoints count). One compiled call (numba) for all
    polylines, clipped to the image.
    """
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError("img must be an (H, W) uint8 array")
    points = np.ascontiguousarray(points, dtype=np.float64)
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    order = np.ascontiguousarray(order, dtype=np.int64)
    values = np.ascontiguousarray(values, dtype=np.int64)
    if points.ndim != 2 or points.shape[1:] != (2,) or values.shape != (len(offsets) - 1,):
        raise ValueError("points must be (P, 2), offsets (L + 1,) and values (L,)")
    # The loop checks order, offsets, values and points itself (cheaper than numpy here).
    _compiled("polylines")(img, points, offsets, order, values, closed)


def _draw_polylines_loop(
    img: np.ndarray,
    points: np.ndarray,
    offsets: np.ndarray,
    order: np.ndarray,
    values: np.ndarray,
    closed: bool,
) -> None:
    height, width = img.shape[0], img.shape[1]
    for k in range(len(order)):
        line = order[k]
        if line < 0 or line >= len(values):
            raise ValueError("order must index the polylines")
        a, b = offsets[line], offsets[line + 1]
        if a < 0 or b < a or b > len(points):
            raise ValueError("offsets must be non-decreasing indices into points")
        if values[line] < 0 or values[line] > 255:
            raise ValueError("values must be in 0..255")
        for i in range(a, b):
            if not (math.isfinite(points[i, 0]) and math.isfinite(points[i, 1])):
                raise ValueError("points must be finite")
        value = np.uint8(values[line])
        if b - a == 1:  # a single point: its pixel (compared before rounding: any size)
            x, y = points[a, 0] + 0.5, points[a, 1] + 0.5
            if 0.0 <= x < width and 0.0 <= y < height:
                img[math.floor(y), math.floor(x)] = value
        for s in range(b - a - 1 + (1 if closed and b - a > 2 else 0)):
            i, j = a + s, a + s + 1 if a + s + 1 < b else a
            # Step along the major axis (u), one pixel per step; v is the minor axis.
            steep = abs(points[j, 1] - points[i, 1]) > abs(points[j, 0] - points[i, 0])
            u_axis = 1 if steep else 0
            u0, v0 = points[i, u_axis], points[i, 1 - u_axis]
            u1, v1 = points[j, u_axis], points[j, 1 - u_axis]
            if u1 < u0:
                u0, v0, u1, v1 = u1, v1, u0, v0
            slope = (v1 - v0) / (u1 - u0) if u1 != u0 else 0.0
            u_size, v_size = (height, width) if steep else (width, height)
            first = max(math.floor(min(max(u0 + 0.5, -1.0), u_size)), 0)
            last = math.floor(min(max(u1 + 0.5, -1.0), u_size - 0.5))
            for u in range(first, last + 1):
                v = math.floor(min(max(v0 + (u - u0) * slope + 0.5, -1.0), v_size))
                if 0 <= v < v_size:
                    if steep:
                        img[u, v] = value
                    else:
                        img[v, u] = value


def simplify_polylines(
    points: np.ndarray, offsets: np.ndarray, tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Douglas-Peucker simplification of every polyline with 3+ points, once per scene.

    WOMD samples the roadgraph every 0.5 m, far below a pixel at MotionCNN's scale;
    a tolerance well under a pixel keeps the drawing and cuts most of the points.
    Every dropped point lies within ``tolerance`` of the simplified polyline (distance
    to its segments). Returns new float64 (points, offsets) with the same polylines
    in the same order. One compiled call for all polylines (numba), far cheaper than
    OpenCV's ``approxPolyDP`` called per polyline (see docs/performance.md).
    """
    if tolerance <= 0 or len(points) == 0:
        return points, offsets
    pts = np.ascontiguousarray(points, dtype=np.float64)
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    keep = np.zeros(len(pts), bool)
    _compiled("simplify")(pts, offsets, float(tolerance), keep)
    kept_before = np.concatenate(([0], np.cumsum(keep)))
    return pts[keep], kept_before[offsets].astype(np.int64)


def _simplify_loop(
    points: np.ndarray, offsets: np.ndarray, tolerance: float, keep: np.ndarray
) -> None:
    # Douglas-Peucker per polyline with an explicit stack of (first, last) index
    # ranges: keep the point farthest from the segment first-last if it is farther
    # than the tolerance, then split the range there.
    tol2 = tolerance * tolerance
    stack = np.empty((len(points) + 2, 2), np.int64)
    for k in range(len(offsets) - 1):
        a, b = offsets[k], offsets[k + 1]
        if b - a <= 2:
            keep[a:b] = True
            continue
        keep[a] = True
        keep[b - 1] = True
        stack[0, 0], stack[0, 1] = a, b - 1
        top = 1
        while top > 0:
            top -= 1
            first, last = stack[top, 0], stack[top, 1]
            if last - first < 2:
                continue
            x0, y0 = points[first, 0], points[first, 1]
            dx, dy = points[last, 0] - x0, points[last, 1] - y0
            length2 = dx * dx + dy * dy
            far, far_d2 = -1, -1.0
            for i in range(first + 1, last):
                px, py = points[i, 0] - x0, points[i, 1] - y0
                if length2 > 0:
                    u = min(max((px * dx + py * dy) / length2, 0.0), 1.0)
                    px, py = px - u * dx, py - u * dy
                d2 = px * px + py * py
                if d2 > far_d2:
                    far, far_d2 = i, d2
            if far_d2 > tol2:
                keep[far] = True
                stack[top, 0], stack[top, 1] = first, far
                stack[top + 1, 0], stack[top + 1, 1] = far, last
                top += 2


def visible_polylines(
    points: np.ndarray, offsets: np.ndarray, bounds: tuple[int, int, int, int]
) -> np.ndarray:
    """Mask of polylines whose point bounds meet ``bounds``; empty polylines are not visible."""
    n = len(offsets) - 1
    if n == 0 or len(points) == 0:
        return np.zeros(n, bool)
    lengths = np.diff(offsets)
    nonempty = lengths > 0
    starts = offsets[:-1][nonempty]
    lo = np.minimum.reduceat(points, starts, axis=0)
    hi = np.maximum.reduceat(points, starts, axis=0)
    x0, y0, x1, y1 = bounds
    vis = (hi[:, 0] >= x0) & (lo[:, 0] <= x1) & (hi[:, 1] >= y0) & (lo[:, 1] <= y1)
    out = np.zeros(n, bool)
    out[nonempty] = vis
    return out


#: The compiled kernels: loop function and numba signature, by name.
_KERNELS = {
    "fill": (
        _fill_parallelograms_loop,
        "void(uint8[:, :, :], float64[:, :, ::1], int64[::1], uint8)",
    ),
    "simplify": (_simplify_loop, "void(float64[:, ::1], int64[::1], float64, boolean[::1])"),
    "polylines": (
        _draw_polylines_loop,
        "void(uint8[:, :], float64[:, ::1], int64[::1], int64[::1], int64[::1], boolean)",
    ),
}
