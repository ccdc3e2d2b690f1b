"""Clipping of far and huge geometry, so that any finite input draws safely and cheaply.

:func:`world_bounds` (once per scene), :func:`surely_inside` and :func:`inside` decide
whether a target needs clipping at all; :func:`clip_polylines` and :func:`clip_boxes`
clip what lies outside a safe rectangle around the raster, leaving the rest untouched.

Specification: docs/user-guide.md, "Far and huge geometry".
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from rasterkit.frame import AgentFrame

Rect = tuple[float, float, float, float]

#: How far (pixels) outside the raster polylines are clipped to by the compiled line
#: kernel's layer, and boxes by both fills: more than a pixel, so that no pixel of the
#: new edges (or of OpenCV's rounding of them) lands in the raster.
CLIP_MARGIN_PX = 2.0


def image_rect(width: int, height: int, margin: float, scale: float = 1.0) -> Rect:
    """The rectangle holding every pixel square of a ``width`` x ``height`` raster,
    grown by ``margin`` pixels, in units of ``1 / scale`` pixel (pixel centres are
    integers, so the squares span -0.5 ... width - 0.5)."""
    return (
        (-0.5 - margin) * scale,
        (-0.5 - margin) * scale,
        (width - 0.5 + margin) * scale,
        (height - 0.5 + margin) * scale,
    )


def world_bounds(points: np.ndarray) -> Rect | None:
    """A square (x0, y0, x1, y1) holding the finite points of ``points`` (..., 2) (world
    metres; NaN ones are left out), None if there are none: computed once per scene, so
    that :func:`surely_inside` can skip each target's check. The smallest and largest
    coordinate of either axis: two contiguous reductions (numpy reduces a (n, 2) array
    along its first axis slowly)."""
    if points.size == 0:
        return None
    lo, hi = float(np.fmin.reduce(points, axis=None)), float(np.fmax.reduce(points, axis=None))
    return None if math.isnan(lo) else (lo, lo, hi, hi)


def surely_inside(bounds: Rect | None, frame: AgentFrame, rect: Rect, scale: float = 1.0) -> bool:
    """Whether every world point in ``bounds`` certainly maps inside ``rect`` (in units of
    1/``scale`` pixel) in ``frame``: a few scalar operations per target instead of a pass
    over its points. Every such point lies within the distance to the bounds' farthest
    corner from the target, which the frame scales and puts at the target's pixel; False
    only means "look closer" (:func:`inside`)."""
    if bounds is None:
        return True
    cx, cy = frame.center.tolist()
    dx = max(abs(bounds[0] - cx), abs(bounds[2] - cx))
    dy = max(abs(bounds[1] - cy), abs(bounds[3] - cy))
    g = frame.geometry
    reach = math.hypot(dx, dy) * g.pixels_per_metre * scale * (1 + 1e-9) + scale
    tx, ty = g.target_pixel[0] * scale, g.target_pixel[1] * scale
    x_fits = tx - reach >= rect[0] and tx + reach <= rect[2]
    return x_fits and ty - reach >= rect[1] and ty + reach <= rect[3]


def inside(points: np.ndarray, rect: Rect) -> bool:
    """Whether every point of ``points`` (..., 2) lies in ``rect``: one min and one max
    over the whole array, then per axis only if the rectangle is not square."""
    if points.size == 0:
        return True
    lo, hi = points.min(), points.max()
    if lo >= max(rect[0], rect[1]) and hi <= min(rect[2], rect[3]):
        return True
    if lo < min(rect[0], rect[1]) or hi > max(rect[2], rect[3]):
        return False
    x, y = points[..., 0], points[..., 1]
    return bool(
        x.min() >= rect[0] and x.max() <= rect[2] and y.min() >= rect[1] and y.max() <= rect[3]
    )


def inside_mask(points: np.ndarray, rect: Rect) -> np.ndarray:
    """Mask (...) of the points (..., 2) that lie in ``rect``."""
    x, y = points[..., 0], points[..., 1]
    return (x >= rect[0]) & (x <= rect[2]) & (y >= rect[1]) & (y <= rect[3])


def clip_segments(
    p: np.ndarray, q: np.ndarray, rect: Rect
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments ``p`` - ``q`` (n, 2) clipped to ``rect``: (keep (n,), p', q').

    ``keep`` says which segments meet the rectangle. An endpoint inside ``rect`` is
    returned unchanged; one outside is moved along its segment to where the segment
    leaves the rectangle, computed from the other end (``p' = q + s (p - q)`` with
    ``s`` measured from ``q``, and the coordinate of the side it leaves through set to
    that side exactly), so that a far endpoint's magnitude does not swamp the
    sub-pixel position of the part that is drawn (Liang-Barsky, float64). Where both
    ends are far, the line is placed as precisely as float64 holds its endpoints
    (exactly for horizontal and vertical lines).
    """
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    meets_p, p_exit = _exit_point(q, p, rect)
    meets_q, q_exit = _exit_point(p, q, rect)
    p_new = np.where(inside_mask(p, rect)[:, None], p, p_exit)
    q_new = np.where(inside_mask(q, rect)[:, None], q, q_exit)
    return meets_p & meets_q, p_new, q_new


def _exit_point(
    origin: np.ndarray, target: np.ndarray, rect: Rect
) -> tuple[np.ndarray, np.ndarray]:
    """Whether each segment ``origin`` -> ``target`` (n, 2) meets ``rect``, and the last
    point of it inside ``rect`` (``target`` itself when inside), seen from ``origin``."""
    d = target - origin
    n = len(origin)
    enter, leave = np.zeros(n), np.ones(n)
    side, bound = np.full(n, -1), np.zeros(n)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for axis, lo, hi in ((0, rect[0], rect[2]), (1, rect[1], rect[3])):
            o, v = origin[:, axis], d[:, axis]
            a, b = (lo - o) / v, (hi - o) / v
            up, down, within = v > 0, v < 0, (o >= lo) & (o <= hi)
            first = np.where(up, a, np.where(down, b, np.where(within, 0.0, 2.0)))
            last = np.where(up, b, np.where(down, a, np.where(within, 1.0, -1.0)))
            take = last < leave
            leave = np.where(take, last, leave)
            side = np.where(take, axis, side)
            bound = np.where(take, np.where(up, hi, lo), bound)
            enter = np.maximum(enter, first)
        point = origin + leave[:, None] * d
    for axis in (0, 1):
        point[:, axis] = np.where(side == axis, bound, point[:, axis])
    return enter <= leave, point


def clip_polylines(
    points: np.ndarray,
    offsets: np.ndarray,
    order: np.ndarray,
    values: np.ndarray,
    closed: bool,
    rect: Rect,
    safe: Rect,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The polylines ``order`` with their far segments clipped: (points, offsets, order,
    values) to draw instead, in the same order and colours.

    A polyline of ``order`` with a point outside ``safe`` becomes one two-point
    polyline per segment (the closing one too when ``closed`` and it has 3+ points),
    each clipped to ``rect`` (:func:`clip_segments`), dropped if it misses ``rect``;
    the others are kept as they are, single points too (the renderers draw a point
    where it is, or not at all). Their segments are drawn independently either
    way, in one value per polyline, so the pixels of unclipped segments cannot change.
    The new polylines are appended after the old ones (whose points stay, unused);
    the returned order names them in place of the polyline they come from.
    """
    n_lines = len(offsets) - 1
    far = ~inside_mask(points, safe)
    far_before = np.concatenate(([0], np.cumsum(far)))
    hit = far_before[offsets[1:]] > far_before[offsets[:-1]]
    hit &= offsets[1:] - offsets[:-1] > 1  # single points are drawn (or not) as they are
    lines = np.unique(order[hit[order]])
    starts, lengths = offsets[lines], offsets[lines + 1] - offsets[lines]
    n_seg = np.where(lengths > 1, lengths - 1 + ((lengths > 2) & closed), 0)
    first = np.repeat(starts, n_seg)
    k = np.arange(int(n_seg.sum())) - np.repeat(np.cumsum(n_seg) - n_seg, n_seg)
    a = first + k
    closing = k == np.repeat(lengths, n_seg) - 1  # the closing segment ends at the start
    b = np.where(closing, first, a + 1)
    keep, p, q = clip_segments(points[a], points[b], rect)
    owner = np.repeat(lines, n_seg)[keep]
    pieces = np.stack([p[keep], q[keep]], axis=1).reshape(-1, 2)
    new_offsets = np.concatenate([offsets, len(points) + 2 * np.arange(1, len(owner) + 1)])
    new_values = np.concatenate([values, values[owner]])
    count, start = np.ones(n_lines, np.int64), np.arange(n_lines, dtype=np.int64)
    per_line = np.bincount(owner, minlength=n_lines)[lines]
    count[lines] = per_line
    start[lines] = n_lines + np.cumsum(per_line) - per_line  # pieces are sorted by owner
    c, s = count[order], start[order]
    new_order = np.repeat(s, c) + np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
    return np.concatenate([points, pieces]), new_offsets, new_order, new_values


def clip_boxes(
    centres: np.ndarray, half_axes: np.ndarray, rect: Rect
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parallelograms ``centre + u a + v b`` (|u|, |v| <= 1) cut down to ``rect``'s
    extent along their own axes: (corners (n, 4, 2), keep (n,), covers (n,)).

    ``centres`` (n, 2) and ``half_axes`` (n, 2, 2) (rows a and b) are in the units of
    ``rect``. Each box keeps the range of u (and of v) that the rectangle's corners
    span, within [-1, 1]: the result lies in the box and holds every point of the box
    inside ``rect``, so every pixel square inside ``rect`` meets it exactly where it
    meets the box; it spans at most the rectangle's diagonal along each axis, so its
    corners are small numbers whatever the box's size. ``keep`` is False for boxes
    that miss the rectangle's extent along an axis or whose result lies outside it
    (a point far away); ``covers`` is True for boxes that hold the whole rectangle.
    An axis of length zero keeps its range (it adds nothing). Corners in the order
    (-a-b, a-b, a+b, -a+b).
    """
    n = len(centres)
    # Per coordinate, not per (n, 2) row: numpy reduces short rows slowly.
    ox = (rect[0] + rect[2]) / 2 - centres[:, 0]  # the rectangle's centre seen from the box
    oy = (rect[1] + rect[3]) / 2 - centres[:, 1]
    hx, hy = (rect[2] - rect[0]) / 2, (rect[3] - rect[1]) / 2
    keep, covers = np.ones(n, bool), np.ones(n, bool)
    middle, half = [], []
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(2):
            ex, ey = half_axes[:, k, 0], half_axes[:, k, 1]
            e2 = ex * ex + ey * ey
            mid = (ox * ex + oy * ey) / e2  # the rectangle's centre, in units of e
            spread = (np.abs(ex) * hx + np.abs(ey) * hy) / e2  # its half-extent along e
            zero = e2 == 0
            lo = np.where(zero, -1.0, np.maximum(mid - spread, -1.0))
            hi = np.where(zero, 1.0, np.minimum(mid + spread, 1.0))
            keep &= lo <= hi
            covers &= ~zero & (mid - spread >= -1.0) & (mid + spread <= 1.0)
            middle.append((lo + hi) / 2)
            half.append((hi - lo) / 2)
    (ax, ay), (bx, by) = (half_axes[:, k].T * half[k] for k in range(2))
    cx = centres[:, 0] + half_axes[:, 0, 0] * middle[0] + half_axes[:, 1, 0] * middle[1]
    cy = centres[:, 1] + half_axes[:, 0, 1] * middle[0] + half_axes[:, 1, 1] * middle[1]
    corners = np.empty((n, 4, 2))
    for c, (su, sv) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
        corners[:, c, 0] = cx + su * ax + sv * bx
        corners[:, c, 1] = cy + su * ay + sv * by
    reach_x, reach_y = np.abs(ax) + np.abs(bx), np.abs(ay) + np.abs(by)
    keep &= (cx + reach_x >= rect[0]) & (cx - reach_x <= rect[2])
    keep &= (cy + reach_y >= rect[1]) & (cy - reach_y <= rect[3])
    corners[~keep] = 0.0
    return corners, keep, covers & keep
