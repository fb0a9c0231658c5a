"""Grasp rectangles, reference post-processing and the Cornell rectangle metric.

DESIGN.md sections 3, 5 and 6. Points are numpy arrays of shape [4, 2] in
[row, col] order. This mirrors the original GR-ConvNet evaluation code closely
enough to reproduce ../shared/golden/grconvnet3-ch16/golden.json (41/50).
"""
import math

import numpy as np
from skimage.draw import polygon
from skimage.feature import peak_local_max
from skimage.filters import gaussian


# ---------------------------------------------------------------- rectangles

def load_cornell_rects(path):
    """Read a Cornell cpos/cneg file -> list of int [4, 2] arrays ([row, col]).

    4 lines per rectangle, `x y` each; points are rounded to the nearest pixel;
    a rectangle with any NaN (or unparsable) coordinate is skipped whole.
    """
    with open(path) as f:
        lines = [l for l in f.read().splitlines() if l.strip()]
    rects = []
    for i in range(0, len(lines) - 3, 4):
        try:
            pts = []
            for l in lines[i:i + 4]:
                x, y = (float(v) for v in l.split()[:2])
                if not (math.isfinite(x) and math.isfinite(y)):
                    raise ValueError
                pts.append([int(round(y)), int(round(x))])
            rects.append(np.array(pts, dtype=np.int64))
        except ValueError:
            continue
    return rects


def rect_angle(p):
    dx = p[1, 1] - p[0, 1]
    dy = p[1, 0] - p[0, 0]
    return (math.atan2(-dy, dx) + math.pi / 2) % math.pi - math.pi / 2


def rect_length(p):
    return float(np.hypot(p[1, 1] - p[0, 1], p[1, 0] - p[0, 0]))


def rect_width(p):
    return float(np.hypot(p[2, 1] - p[1, 1], p[2, 0] - p[1, 0]))


def rect_center(p):
    return p.mean(axis=0).astype(np.int64)


def grasp_to_rect(row, col, angle, length, width):
    """DESIGN 5: grasp (centre, angle, length, jaw width) -> float [4, 2] corners."""
    xo, yo = math.cos(angle), math.sin(angle)
    y1, x1 = row + length / 2 * yo, col - length / 2 * xo
    y2, x2 = row - length / 2 * yo, col + length / 2 * xo
    return np.array([
        [y1 - width / 2 * xo, x1 - width / 2 * yo],
        [y2 - width / 2 * xo, x2 - width / 2 * yo],
        [y2 + width / 2 * xo, x2 + width / 2 * yo],
        [y1 + width / 2 * xo, x1 + width / 2 * yo],
    ], dtype=np.float64)


def rect_iou(pred, gt, angle_threshold=math.pi / 6):
    """IoU on the pixel grid (skimage draw.polygon); 0 when angles differ > threshold."""
    if abs((rect_angle(pred) - rect_angle(gt) + math.pi / 2) % math.pi - math.pi / 2) > angle_threshold:
        return 0.0
    rr1, cc1 = polygon(pred[:, 0], pred[:, 1])
    rr2, cc2 = polygon(gt[:, 0], gt[:, 1])
    if rr1.size == 0 or rr2.size == 0:
        return 0.0
    r_max = max(rr1.max(), rr2.max()) + 1
    c_max = max(cc1.max(), cc2.max()) + 1
    canvas = np.zeros((r_max, c_max))
    canvas[rr1, cc1] += 1
    canvas[rr2, cc2] += 1
    union = np.sum(canvas > 0)
    if union == 0:
        return 0.0
    return float(np.sum(canvas == 2) / union)


# ---------------------------------------------------------------- targets

def draw_targets(rects, shape):
    """DESIGN 5 training targets: (pos, cos2t, sin2t, width/150), float32 maps.

    Each GT rectangle is redrawn at a third of its length with its full jaw width;
    pixels inside get pos = 1, cos(2 theta), sin(2 theta), clip(length, 0, 150) / 150.
    """
    pos = np.zeros(shape, np.float32)
    ang = np.zeros(shape, np.float32)
    wid = np.zeros(shape, np.float32)
    for p in rects:
        c = rect_center(p)
        a = rect_angle(p)
        L = rect_length(p)
        compact = grasp_to_rect(c[0], c[1], a, L / 3, rect_width(p))
        rr, cc = polygon(compact[:, 0], compact[:, 1], shape)
        pos[rr, cc] = 1.0
        ang[rr, cc] = a
        wid[rr, cc] = L
    cos = np.cos(2 * ang).astype(np.float32)
    sin = np.sin(2 * ang).astype(np.float32)
    wid = (np.clip(wid, 0.0, 150.0) / 150.0).astype(np.float32)
    return pos, cos, sin, wid


# ---------------------------------------------------------------- post-processing

def post_process(pos, cos, sin, width):
    """Raw network maps (numpy, any leading singleton dims) -> filtered q, angle, width_px."""
    pos = np.asarray(pos, dtype=np.float32).squeeze()
    ang = (np.arctan2(np.asarray(sin, np.float32), np.asarray(cos, np.float32)) / 2.0).squeeze()
    wid = np.asarray(width, dtype=np.float32).squeeze() * 150.0
    q = gaussian(pos, 2.0, preserve_range=True)
    ang = gaussian(ang, 2.0, preserve_range=True)
    wid = gaussian(wid, 1.0, preserve_range=True)
    return q, ang, wid


def detect_grasps(q, ang, wid, num_peaks=1):
    """Top peaks of q (min_distance 20, threshold_abs 0.2, 20 px border excluded).

    Returns a list of dicts: row, col, angle, length (= width map), width (= length / 2), quality.
    """
    peaks = peak_local_max(q, min_distance=20, threshold_abs=0.2, num_peaks=num_peaks)
    out = []
    for r, c in peaks:
        L = float(wid[r, c])
        out.append(dict(row=int(r), col=int(c), angle=float(ang[r, c]), length=L,
                        width=L / 2, quality=float(q[r, c])))
    return out


def evaluate_grasp(g, gt_rects):
    """Max IoU of a detected grasp against the GT rectangles (angle-gated); success if > 0.25."""
    pred = grasp_to_rect(g["row"], g["col"], g["angle"], g["length"], g["width"])
    best = 0.0
    for gt in gt_rects:
        best = max(best, rect_iou(pred, gt))
    return best


def evaluate_outputs(outs, gt_rects, num_peaks=1):
    """Raw maps -> (success, max_iou, grasps). outs = (pos, cos, sin, width)."""
    q, ang, wid = post_process(*outs)
    grasps = detect_grasps(q, ang, wid, num_peaks)
    best = 0.0
    for g in grasps:
        best = max(best, evaluate_grasp(g, gt_rects))
    return best > 0.25, best, grasps
