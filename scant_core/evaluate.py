"""Scores against the synthetic scanner's ground truth (masks for now)."""

from __future__ import annotations

import cv2
import numpy as np

THIN_PREFIXES = ("leg_", "antenna_")


def iou(pred: np.ndarray, truth: np.ndarray) -> float:
    p, t = pred > 0, truth > 0
    union = np.count_nonzero(p | t)
    return float(np.count_nonzero(p & t) / union) if union else 1.0


def _outline(m: np.ndarray) -> np.ndarray:
    m = (m > 0).astype(np.uint8)
    return m & ~cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)), borderType=cv2.BORDER_REPLICATE)


def boundary_f_score(pred: np.ndarray, truth: np.ndarray, tolerance_px: float = 2.0) -> float:
    """F-measure of outline pixels matched within ``tolerance_px`` (the DAVIS contour score)."""
    bp, bt = _outline(pred), _outline(truth)
    if not bp.any() and not bt.any():
        return 1.0
    if not bp.any() or not bt.any():
        return 0.0
    dist_t = cv2.distanceTransform((bt == 0).astype(np.uint8), cv2.DIST_L2, 5)
    dist_p = cv2.distanceTransform((bp == 0).astype(np.uint8), cv2.DIST_L2, 5)
    precision = float(np.mean(dist_t[bp > 0] <= tolerance_px))
    recall = float(np.mean(dist_p[bt > 0] <= tolerance_px))
    return 2 * precision * recall / (precision + recall) if precision + recall else 0.0


def thin_mask(labels: np.ndarray, label_names: list[str]) -> np.ndarray:
    """Ground-truth pixels on legs and antennae, from ground_truth/labels/<view>.png."""
    thin_ids = [i for i, n in enumerate(label_names) if n.startswith(THIN_PREFIXES)]
    return np.isin(labels, thin_ids)


def recall(pred: np.ndarray, where: np.ndarray) -> float:
    n = np.count_nonzero(where)
    return float(np.count_nonzero((pred > 0) & where) / n) if n else 1.0


def lost_outside_band(pred: np.ndarray, truth: np.ndarray, band_px: int = 2) -> int:
    """Specimen pixels missed farther than ``band_px`` inside the true outline."""
    t = (truth > 0).astype(np.uint8)
    inner = cv2.distanceTransform(t, cv2.DIST_L2, 5) > band_px
    return int(np.count_nonzero(inner & (pred == 0)))


def mask_scores(pred: np.ndarray, truth: np.ndarray, labels: np.ndarray | None = None,
                label_names: list[str] | None = None) -> dict:
    out = {"iou": iou(pred, truth), "boundary_f": boundary_f_score(pred, truth),
           "lost_inside": lost_outside_band(pred, truth)}
    if labels is not None and label_names is not None:
        out["thin_recall"] = recall(pred, thin_mask(labels, label_names) & (truth > 0))
    return out
