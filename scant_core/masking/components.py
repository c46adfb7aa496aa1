"""Connected parts of binary masks, for :mod:`scant_core.masking.segment`: labelling, growing,
clearing, pockets of dome seen through the specimen, and holes.

Kept apart from the masking pipeline because at 20 MP these steps were most of its time: each works
on the set pixels (or a box round them) rather than on the whole frame, and each says what it gives
the same as the plain whole-frame version it replaced.
"""

from __future__ import annotations

import cv2
import numpy as np

def _clear(mask: np.ndarray, labels: np.ndarray, stats: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """``mask`` with the components ``ids`` of ``labels`` cleared. Box by box while they are few: at
    20 MP a lookup over the whole label image costs a second."""
    if len(ids) == 0:
        return mask
    if len(ids) > 2000:
        keep = np.ones(len(stats), np.uint8)
        keep[ids] = 0
        return cv2.bitwise_and(mask, keep[labels])
    out = mask.copy()
    for i in ids:
        x, y, w, h = stats[i, :4]
        sub = out[y:y + h, x:x + w]
        sub[labels[y:y + h, x:x + w] == i] = 0
    return out


def _keep_large_parts(binary: np.ndarray, min_px: int) -> np.ndarray:
    """The largest component and any other at least ``min_px`` and a hundredth of it."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    if n <= 1:
        return np.zeros_like(binary)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.zeros(n, np.uint8)
    big = areas.max()
    keep[1:] = (areas >= max(min_px, big // 100)) | (areas == big)
    return keep[labels]


def _fill_holes(binary: np.ndarray) -> np.ndarray:
    """Fill everything the outline encloses (background not reachable from the border)."""
    inv = (binary == 0).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    H, W = binary.shape
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    hole = np.ones(n, bool)
    hole[border] = False
    hole[0] = False
    return (binary | hole[labels].astype(np.uint8)).astype(np.uint8)


def _close_frame_gaps(binary: np.ndarray, max_gap: int) -> np.ndarray:
    """A copy with gaps of at most ``max_gap`` px between set runs along the frame's edge set."""
    out = binary.copy()
    for line in (out[0], out[-1], out[:, 0], out[:, -1]):  # views into out
        on = np.flatnonzero(line)
        for a, gap in zip(on[:-1], np.diff(on)):
            if 1 < gap <= max_gap:
                line[a + 1:a + gap] = 1
    return out


def _nonzero(binary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.nonzero`` of a 2-D uint8 image, in the same (row-major) order, as int32: cv2.findNonZero is
    five times faster at 20 MP."""
    pts = cv2.findNonZero(binary)
    if pts is None:
        return np.zeros(0, np.int32), np.zeros(0, np.int32)
    pts = pts.reshape(-1, 2)
    return np.ascontiguousarray(pts[:, 1]), np.ascontiguousarray(pts[:, 0])


def _label4(binary: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> tuple[int, np.ndarray]:
    """``cv2.connectedComponents(binary, connectivity=4)`` (int32 labels) of a uint8 image whose set
    pixels are ``ys, xs`` (row-major), the same labels, labelled band by band: a 4-connected part
    cannot cross an empty row, and OpenCV numbers 4-connected parts in the order of their first pixel
    (row-major; tested), so each band's labels follow the last band's. Each band is cropped to its
    columns: the sparse pockets of a 20 MP frame are a seventh of its area."""
    labels = np.zeros(binary.shape, np.int32)
    n = 1
    if len(ys) == 0:
        return n, labels
    cut = np.flatnonzero(np.diff(ys) > 1) + 1  # where a band of rows ends
    for a, b in zip(np.r_[0, cut].tolist(), np.r_[cut, len(ys)].tolist()):
        r0, r1 = int(ys[a]), int(ys[b - 1]) + 1
        c0, c1 = int(xs[a:b].min()), int(xs[a:b].max()) + 1
        k, part = cv2.connectedComponents(np.ascontiguousarray(binary[r0:r1, c0:c1]), connectivity=4,
                                          ltype=cv2.CV_32S)
        if k > 1:
            np.add(part, n - 1, out=labels[r0:r1, c0:c1], where=part > 0)
            n += k - 1
    return n, labels


def _pockets(regions: np.ndarray, dist: np.ndarray, min_slope: float, min_px: int, ring_px: int = 1) -> np.ndarray:
    """The components of ``regions`` (0/1, 4-connected) of at least ``min_px`` whose ring's mean slope
    of ``dist`` reaches ``min_slope`` per pixel: dome seen through the specimen (uint8 0/1)."""
    ys, xs, _ = _pocket_pixels(regions, dist, min_slope, min_px, ring_px)
    out = np.zeros(regions.shape, np.uint8)
    out[ys, xs] = 1
    return out


def _pocket_pixels(regions: np.ndarray, dist: np.ndarray, min_slope: float, min_px: int, ring_px: int = 1):
    """:func:`_pockets` as pixels: (ys, xs) of the pockets' pixels in row-major order and each one's
    label among the 4-connected components of ``regions``. Labels without statistics and areas counted
    at the set pixels only: the statistics' pass over every pixel (the empty ones are label 0's) was
    most of a 20 MP frame's labelling time."""
    ys, xs = _nonzero(regions)
    none = (ys, xs, np.zeros(0, np.int32))
    if len(ys) == 0:
        return none
    n, labels = _label4(regions, ys, xs)
    ids = labels[ys, xs]
    big = np.bincount(ids, minlength=n) >= min_px
    big[0] = False
    if not big.any():
        return none
    keep = big & (_rim_slope(regions, labels, n, dist, ys, xs, ids, big, ring_px) >= min_slope)
    sel = keep[ids]
    return ys[sel], xs[sel], ids[sel]


def _rim_slope(regions: np.ndarray, labels: np.ndarray, n: int, dist: np.ndarray, ys_r: np.ndarray,
               xs_r: np.ndarray, ids: np.ndarray, wanted: np.ndarray, ring_px: int = 1) -> np.ndarray:
    """Per component of ``labels`` (those of ``regions``, 0/1, whose set pixels are ``ys_r, xs_r`` with
    labels ``ids``): the mean slope of ``dist`` (Sobel, per pixel) on the ring round it. Only for the
    ``wanted`` components (others 0): the ring pixels near them, each owned, as before, by the largest
    label within reach, so their sums are the same, pixel for pixel and in the same order."""
    k = 2 * ring_px + 1
    H, W = labels.shape
    on = wanted[ids]
    ys_r, xs_r = ys_r[on], xs_r[on]
    # The ring lies within ring_px of those components: only their box is worked on.
    r0, r1 = max(int(ys_r[0]) - ring_px, 0), min(int(ys_r[-1]) + ring_px + 1, H)
    c0, c1 = max(int(xs_r.min()) - ring_px, 0), min(int(xs_r.max()) + ring_px + 1, W)
    near = np.zeros((r1 - r0, c1 - c0), np.uint8)
    near[ys_r - r0, xs_r - c0] = 1
    ring = cv2.subtract(cv2.dilate(near, np.ones((k, k), np.uint8)), regions[r0:r1, c0:c1])
    # The stencil stays inside the image.
    ring[:max(1 - r0, 0), :] = 0
    ring[ring.shape[0] - max(r1 - (H - 1), 0):, :] = 0
    ring[:, :max(1 - c0, 0)] = 0
    ring[:, ring.shape[1] - max(c1 - (W - 1), 0):] = 0
    ys, xs = _nonzero(ring)
    ys += r0
    xs += c0
    # Each ring pixel's owner: the largest label within reach (a dilation of the labels), gathered at
    # the ring's pixels only: dilating the whole label image in float cost a second at 20 MP.
    owner = np.zeros(len(ys), np.int32)
    for dy in range(-ring_px, ring_px + 1):
        for dx in range(-ring_px, ring_px + 1):
            np.maximum(owner, labels[np.clip(ys + dy, 0, H - 1), np.clip(xs + dx, 0, W - 1)], out=owner)
    mine = wanted[owner]
    ys, xs, owner = ys[mine], xs[mine], owner[mine]

    def at(dy, dx):  # only the stencil's pixels, not the whole (20 MP) image, in float
        return dist[ys + dy, xs + dx].astype(np.float32)

    gx = at(-1, 1) + 2 * at(0, 1) + at(1, 1) - at(-1, -1) - 2 * at(0, -1) - at(1, -1)
    gy = at(1, -1) + 2 * at(1, 0) + at(1, 1) - at(-1, -1) - 2 * at(-1, 0) - at(-1, 1)
    total = np.bincount(owner, weights=np.hypot(gx, gy) / 8.0, minlength=n)
    return total / np.maximum(np.bincount(owner, minlength=n), 1)


MAX_FLOOD_PARTS = 255  # the flood fill's mask numbers the parts in 8 bits


def _grow_into(weak: np.ndarray, seed: np.ndarray):
    """Seed plus every 8-connected component of ``weak`` that touches it; and the labelling (labels,
    stats, which labels are kept), whose kept labels are the result's parts.

    Flood-filled from the seed, part by part (0.02 s at 20 MP, against 0.13 s to label every part of
    the frame, dust and all, with statistics). The parts are numbered in the order the seed's outline
    meets them, not as OpenCV's labelling would; only ``_clean_parts``' choice of the largest part
    could see that, on a tie, and ties are settled by that labelling (``_largest``)."""
    both = cv2.bitwise_or(weak, seed)
    H, W = both.shape
    # Every part the seed touches holds a pixel of the seed's outline (unless the seed is the frame).
    ys, xs = _nonzero(cv2.subtract(seed, cv2.erode(seed, np.ones((3, 3), np.uint8))))
    if len(ys) == 0:
        ys, xs = _nonzero(seed)
    fill = np.zeros((H + 2, W + 2), np.uint8)  # floodFill's mask, one pixel wider all round
    stats = [np.zeros(5, np.int32)]
    while len(ys):
        k = len(stats)
        if k > MAX_FLOOD_PARTS:
            return _grow_into_labelled(weak, seed)
        area, _, _, (x, y, w, h) = cv2.floodFill(both, fill, (int(xs[0]), int(ys[0])), 0, 0, 0,
                                                 8 | cv2.FLOODFILL_MASK_ONLY | (k << 8))
        stats.append(np.array([x, y, w, h, area], np.int32))
        left = fill[ys + 1, xs + 1] == 0
        ys, xs = ys[left], xs[left]
    labels = fill[1:-1, 1:-1]
    stats = np.array(stats, np.int32)
    alive = np.ones(len(stats), bool)
    alive[0] = False
    return cv2.threshold(labels, 0, 1, cv2.THRESH_BINARY)[1], (labels, stats, alive, both)


def _grow_into_labelled(weak: np.ndarray, seed: np.ndarray):
    """:func:`_grow_into` by labelling the whole frame (for a seed touching more parts than the flood
    fill can number)."""
    both = cv2.bitwise_or(weak, seed)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(both, connectivity=8, ltype=cv2.CV_32S)
    touched = np.zeros(n, bool)
    ys, xs = _nonzero(seed)
    touched[labels[ys, xs]] = True
    touched[0] = False
    return _clear(both, labels, stats, np.flatnonzero(~touched[1:]) + 1), (labels, stats, touched, None)


def _largest(labels: np.ndarray, stats: np.ndarray, alive: np.ndarray, both: np.ndarray | None) -> int:
    """The alive part with the largest area; of equal ones, the first in OpenCV's labelling of ``both``
    (what the whole frame's labelling chose; ``both`` None: ``labels`` is that labelling)."""
    areas = np.where(alive, stats[:, cv2.CC_STAT_AREA], -1)
    tied = np.flatnonzero(areas == areas.max())
    if len(tied) == 1 or both is None:
        return int(tied[0])
    _, full = cv2.connectedComponents(both, connectivity=8, ltype=cv2.CV_32S)
    first = []
    for i in tied:
        x, y, w, h = stats[i, :4]
        ys, xs = _nonzero(cv2.compare(labels[y:y + h, x:x + w], int(i), cv2.CMP_EQ))
        first.append(full[y + ys[0], x + xs[0]])
    return int(tied[int(np.argmin(first))])


def _bbox(binary: np.ndarray, pad: int):
    """Slices of the box around the set pixels, ``pad`` wider on every side, or None."""
    x, y, w, h = cv2.boundingRect(binary)  # 30 times faster than reducing rows and columns at 20 MP
    if w == 0:
        return None
    H, W = binary.shape
    return (slice(max(y - pad, 0), min(y + h + pad, H)), slice(max(x - pad, 0), min(x + w + pad, W)))


def _fill_small_holes(binary: np.ndarray, max_px: int) -> np.ndarray:
    """``binary`` (0/1) with its holes under ``max_px`` (4-connected parts of the unset pixels) set."""
    box = _bbox(binary, 2)  # holes lie inside the specimen's box: label only that
    if box is None:
        return binary
    sub = binary[box]
    inv = cv2.compare(sub, 0, cv2.CMP_EQ)
    n, labels = cv2.connectedComponents(inv, connectivity=4, ltype=cv2.CV_32S)
    # The dome round the specimen is one part, most of the box: the others' pixels are counted apart
    # (an area pass over the whole box was most of this step's time at 20 MP), its own by subtraction.
    rim = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    rim = rim[rim > 0]
    outside = int(np.bincount(rim).argmax()) if len(rim) else -1
    rest = cv2.bitwise_and(cv2.compare(labels, outside, cv2.CMP_NE), inv)
    ys, xs = _nonzero(rest)
    ids = labels[ys, xs]
    area = np.bincount(ids, minlength=n)
    if outside > 0:
        area[outside] = cv2.countNonZero(inv) - len(ys)
    small = area < max_px
    small[0] = False
    out = binary.copy()
    o = out[box]
    sel = small[ids]
    o[ys[sel], xs[sel]] = 1
    if outside > 0 and small[outside]:
        o[labels == outside] = 1
    return out
