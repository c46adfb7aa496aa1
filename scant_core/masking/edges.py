"""The random-forest edge detector: is this pixel on the specimen's outline?

Texture inside a specimen has strong edges too; what marks the outline is an
edge with the dome on one side. Each pixel gets a few cheap features (its
distance from the fitted dome at several scales, the gradient of that
distance, contrast-enhanced grey-level gradients, local variance), and a
forest trained on synthetic scans with known outlines (``train.py``) says
how likely the pixel is outline. Only pixels near some change in the
distance map are classified; the rest cannot be outline.

The alternative detector is OpenCV's structured forest (``cv2.ximgproc``)
with a model file the user supplies, as the reference scanner used.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

MODEL_PATH = Path(__file__).with_name("edge_forest.yml.gz")
MODEL_NOTE = Path(__file__).with_name("edge_forest.json")

FEATURES = (
    "distance", "distance_s1", "distance_s2.5", "grad_distance_s1", "grad_distance_s2", "range_distance_5",
    "log_grey_s1.5", "grad_grey_s1", "std_grey_5", "grey", "signed_luminance", "chroma",
)
# Pixels whose 5 x 5 distance range is below this share of the threshold cannot be outline.
CANDIDATE_RANGE = 0.6
# ... and pixels with no dome-like pixel (distance under 1.5 thresholds) within 2 px cannot either.
DOME_LIKE = 1.5


def clahe_grey(rgb8: np.ndarray, clip: float, tiles: int) -> np.ndarray:
    grey = cv2.cvtColor(rgb8, cv2.COLOR_RGB2GRAY)
    return cv2.createCLAHE(clipLimit=clip, tileGridSize=(tiles, tiles)).apply(grey)


def edge_features(rgb8: np.ndarray, bg_image: np.ndarray, distance: np.ndarray, threshold: float,
                  clahe_clip: float = 1.0, clahe_tiles: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel features (H, W, F) float32 and the candidate mask (H, W) bool.

    ``distance`` is the relative distance from the dome (uint8, 255 = 1.0) and
    ``threshold`` the specimen threshold on the same scale as a fraction;
    distances are expressed in units of the threshold so that one forest
    serves every exposure and noise level.
    """
    t = max(threshold * 255.0, 1.0)
    d, d1, rng, candidates = distance_features(distance, threshold)
    d2 = cv2.GaussianBlur(d, (0, 0), 2.5)
    g1 = _grad(d1)
    g2 = _grad(cv2.GaussianBlur(d, (0, 0), 2.0))
    grey = clahe_grey(rgb8, clahe_clip, clahe_tiles).astype(np.float32) / 255.0
    log = np.abs(cv2.Laplacian(cv2.GaussianBlur(grey, (0, 0), 1.5), cv2.CV_32F, ksize=3))
    gg = _grad(cv2.GaussianBlur(grey, (0, 0), 1.0))
    mean = cv2.blur(grey, (5, 5))
    std = np.sqrt(np.maximum(cv2.blur(grey * grey, (5, 5)) - mean * mean, 0))
    lum = rgb8.astype(np.float32).mean(axis=2)
    blum = np.maximum(bg_image.astype(np.float32).mean(axis=2), 1.0)
    signed = (lum - blum) / blum * 255.0 / t
    ratio = rgb8.astype(np.float32) / np.maximum(bg_image.astype(np.float32), 1.0)
    chroma = (ratio.max(axis=2) - ratio.min(axis=2)) * 255.0 / t
    feats = np.stack([d, d1, d2, g1, g2, rng, log * 10, gg * 10, std * 10, grey, signed, chroma], axis=-1)
    np.clip(feats, -50, 50, out=feats)
    return feats, candidates


def distance_features(distance: np.ndarray, threshold: float) -> tuple[np.ndarray, ...]:
    """The distance features alone (in thresholds, float32): denoised, smoothed (σ 1) and its 5 x 5
    range, and the outline candidates (H, W) bool. All the default detector needs: the other nine
    features cost most of ``edge_features``' time."""
    t = max(threshold * 255.0, 1.0)
    # Median then Gaussian: salt noise out, then sensor noise down.
    d = cv2.GaussianBlur(cv2.medianBlur(distance, 3), (0, 0), 0.7).astype(np.float32) / t
    d1 = cv2.GaussianBlur(d, (0, 0), 1.0)
    kernel = np.ones((5, 5), np.uint8)
    rng = (cv2.dilate(d, kernel) - cv2.erode(d, kernel))
    # The outline changes the distance and touches the dome; texture deep inside the specimen
    # only does the first, so it is never classified (most of the cost saved).
    candidates = (rng > CANDIDATE_RANGE) & (cv2.erode(d, kernel) < DOME_LIKE)
    return d, d1, rng, candidates


def _grad(img: np.ndarray) -> np.ndarray:
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.magnitude(gx, gy)


class EdgeForest:
    """An OpenCV random forest over :data:`FEATURES`; ``probability`` maps candidates to P(outline)."""

    def __init__(self, model: "cv2.ml.RTrees", note: dict | None = None):
        self.model = model
        self.note = note or {}

    @classmethod
    def load(cls, path: Path = MODEL_PATH) -> "EdgeForest":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: edge model missing; retrain it with "
                                    "`python -m scant_core.masking.train` or reinstall scant")
        model = cv2.ml.RTrees_load(str(path))
        note_path = path.with_name(path.name.replace(".yml.gz", ".json"))
        note = json.loads(note_path.read_text()) if note_path.is_file() else {}
        if note.get("features") and tuple(note["features"]) != FEATURES:
            raise ValueError(f"{path}: trained on other features ({len(note['features'])}); retrain it")
        return cls(model, note)

    def probability(self, features: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """P(outline) per pixel (float32, 0 off the candidates): the share of trees voting outline."""
        out = np.zeros(candidates.shape, np.float32)
        samples = features[candidates]
        if len(samples) == 0:
            return out
        n_trees = max(int(self.model.getTermCriteria()[1]), 1)
        # RAW_OUTPUT on a classifier forest gives the vote count for class 1 ... only for
        # two classes via predict's flags; votes are the portable way.
        votes = self.model.getVotes(np.ascontiguousarray(samples, np.float32), 0)
        # First row holds the class labels; columns in that order.
        labels = votes[0]
        col = int(np.flatnonzero(labels == 1)[0]) if np.any(labels == 1) else None
        if col is None:
            return out
        counts = votes[1:, col].astype(np.float32)
        out[candidates] = counts / max(float(votes[1:].sum(axis=1).max()), float(n_trees), 1.0)
        return out


def structured_edges(rgb8: np.ndarray, model_path: str) -> np.ndarray:
    """OpenCV's structured-forest edge strength (0..1) with a user-supplied model file."""
    path = Path(model_path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: structured-edge model not found; download OpenCV's model.yml.gz "
                                "or use detector: forest")
    detector = cv2.ximgproc.createStructuredEdgeDetection(str(path))
    return detector.detectEdges(rgb8.astype(np.float32) / 255.0)
