"""Independent mask benchmark inputs: drawn insects on a dome, made without scant_core.synthetic.

Written from a description of what a third party would test a dome masker with, not from the
project's renderer, so that masking is not scored on the images it was tuned on. Everything is
drawn with OpenCV at 4x the output size and reduced by area, so every output pixel's coverage
(0..1) is known exactly; the truth mask is coverage >= 0.5.

* the dome: a base colour, a lit-from-one-side gradient and a broad uneven blob of light, and a
  vignette that falls steeply beyond a radius, so that the frame's corners are dark; dust specks
  (dark, 0.5-1.5 px, not specimen);
* the insect: a thorax, abdomen and head (ellipses, 1/f-like texture), six legs as thin
  polylines (1.2-3.5 px) that bend, cross one another and loop back to the body so that dome of
  every size is enclosed (from a few pixels to thousands), two antennae, hairs (setae) a quarter
  of a pixel wide sticking out of the body, a semi-transparent wing (membrane alpha 0.25-0.45,
  tinted) with dark veins, and specular highlights on the body (bright, soft spots) and one
  small pale spot on the abdomen (a pinhole-sized specimen region close to the dome's colour);
* variants: ``normal`` (brown on a light dome), ``pale`` (pale specimen on a pale dome) and
  ``dark`` (dark specimen on a dark dome);
* the camera: Gaussian blur (sigma 0.5-0.9 px) of the composed image, sensor noise, 8 bits.

``make_view(seed, size, variant)`` returns an :class:`IndependentView`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SS = 4  # supersampling: drawn at 4x, reduced by area
VARIANTS = ("normal", "pale", "dark")
LABELS = ("background", "body", "leg", "antenna", "hair", "wing")


@dataclass
class IndependentView:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    coverage: np.ndarray  # (H, W) float32, the share of each pixel the specimen covers
    labels: np.ndarray  # (H, W) uint8, index into LABELS: the part covering most of the pixel
    variant: str
    seed: int
    # The specimen's true opacity in the image as rendered: 1 where opaque, the membrane's alpha on
    # the bare wing, blurred by the camera and reduced as the image was. What a perfect matte
    # recovers; `coverage` is the geometry before the camera's blur.
    opacity: np.ndarray | None = None
    wing: np.ndarray | None = None  # (H, W) float32, the bare membrane's share of each pixel

    @property
    def truth(self) -> np.ndarray:
        return self.coverage >= 0.5

    @property
    def label_names(self) -> list[str]:
        # evaluate.thin_mask counts names starting with "leg_" / "antenna_".
        return ["background", "body", "leg_", "antenna_", "hair", "wing"]


def _noise_1f(rng, h, w, octaves=5) -> np.ndarray:
    """Roughly 1/f noise in 0..1: blurred white noise, equal weight per octave."""
    out = np.zeros((h, w), np.float32)
    for k in range(octaves):
        s = 2.0 ** k
        out += cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), s) * s ** 0.5
    out -= out.min()
    return out / max(out.max(), 1e-6)


def _dome(rng, H, W, variant) -> np.ndarray:
    base = {"normal": (205, 200, 190), "pale": (222, 220, 214), "dark": (78, 78, 84), "chroma": (60, 165, 80)}[variant]
    base = np.array(base, np.float32) * rng.uniform(0.93, 1.05, 3).astype(np.float32)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    x, y = xx / W * 2 - 1, yy / H * 2 - 1
    a = rng.uniform(0, 2 * np.pi)
    light = 1 + rng.uniform(0.05, 0.12) * (np.cos(a) * x + np.sin(a) * y)
    bx, by = rng.uniform(-0.6, 0.6, 2)
    light += rng.uniform(0.03, 0.08) * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / 0.5)
    r = np.hypot(x * W, y * H) / np.hypot(W, H)  # 1 at the corners
    r0 = rng.uniform(0.75, 0.9)
    vig = 1 - rng.uniform(0.2, 0.45) * np.clip((r - r0) / (1.0 - r0), 0, 1) ** 1.6  # steep: dark corners
    return base[None, None, :] * (light * vig)[:, :, None]


def _ellipse_mask(h, w, c, axes, angle) -> np.ndarray:
    m = np.zeros((h, w), np.uint8)
    cv2.ellipse(m, (int(c[0]), int(c[1])), (max(int(axes[0]), 1), max(int(axes[1]), 1)), float(angle), 0, 360, 1, -1)
    return m


def _polyline_mask(h, w, pts, thick) -> np.ndarray:
    m = np.zeros((h, w), np.uint8)
    cv2.polylines(m, [np.round(np.asarray(pts)).astype(np.int32).reshape(-1, 1, 2)], False, 1, max(int(round(thick)), 1))
    return m


def make_view(seed: int, size: tuple[int, int] = (1280, 960), variant: str | None = None) -> IndependentView:
    rng = np.random.default_rng(seed)
    variant = variant or VARIANTS[seed % len(VARIANTS)]
    W, H = size
    h, w = H * SS, W * SS
    u = min(W, H) * SS / 960.0  # drawing unit: 4x pixels at 960 px short side
    dome = _dome(rng, H, W, variant)
    dome4 = cv2.resize(dome, (w, h), interpolation=cv2.INTER_LINEAR)
    if variant in ("normal", "chroma"):
        body_col, leg_col = np.array([95, 62, 35], np.float32), np.array([70, 45, 25], np.float32)
    elif variant == "pale":
        body_col, leg_col = np.array([196, 186, 160], np.float32), np.array([178, 165, 135], np.float32)
    else:
        body_col, leg_col = np.array([38, 34, 30], np.float32), np.array([30, 27, 25], np.float32)
    body_col *= rng.uniform(0.92, 1.08)

    cx, cy = w * rng.uniform(0.42, 0.58), h * rng.uniform(0.45, 0.55)
    ang = rng.uniform(-35, 35)
    ca, sa = np.cos(np.radians(ang)), np.sin(np.radians(ang))

    def P(ax, ay):  # body frame (along, across) in units -> image coordinates (4x)
        return np.array([cx + (ax * ca - ay * sa) * u, cy + (ax * sa + ay * ca) * u])

    L = rng.uniform(0.85, 1.15)  # size
    parts = {
        "abdomen": (P(-150 * L, 0), (150 * L, 78 * L)),
        "thorax": (P(40 * L, 0), (62 * L, 52 * L)),
        "head": (P(135 * L, 0), (40 * L, 38 * L)),
    }
    body = np.zeros((h, w), np.uint8)
    for c, axes in parts.values():
        body |= _ellipse_mask(h, w, c, np.array(axes) * u, ang)
    # Legs: three pairs from the thorax. Each bends twice; the front pair crosses the middle pair,
    # one hind leg loops back to the abdomen, so dome is enclosed between legs and body.
    legs = np.zeros((h, w), np.uint8)
    antennae = np.zeros((h, w), np.uint8)
    hairs = np.zeros((h, w), np.uint8)
    for side in (-1, 1):
        for k, base_x in enumerate((70, 40, 10)):
            th = rng.uniform(1.2, 3.5) * SS
            b = P(base_x * L, side * 30 * L)
            if k == 0:  # front: forwards and across the middle leg
                pts = [b, P((base_x + 60) * L, side * 120 * L), P((base_x - 20) * L, side * 230 * L),
                       P((base_x - 90) * L, side * 260 * L)]
            elif k == 1:  # middle: sideways, then forwards, crossing the front leg
                pts = [b, P((base_x - 10) * L, side * 150 * L), P((base_x + 70) * L, side * 200 * L),
                       P((base_x + 150) * L, side * 270 * L)]
            else:  # hind: back along the abdomen, and (one side) back onto it
                tip = P(-230 * L, side * 70 * L) if side == 1 else P(-300 * L, side * 200 * L)
                pts = [b, P(-30 * L, side * 140 * L), P(-160 * L, side * 150 * L), tip]
            pts = [p + rng.normal(0, 6 * u, 2) for p in pts]
            legs |= _polyline_mask(h, w, pts, th)
        a0 = P(170 * L, side * 15 * L)
        pts = [a0, P(230 * L, side * 40 * L), P(300 * L, side * 95 * L), P(340 * L, side * 120 * L)]
        antennae |= _polyline_mask(h, w, pts, rng.uniform(1.0, 1.8) * SS)
    # Two legs crossing at a shallow angle next to the thorax: small pockets (a few to ~100 px).
    for side in (-1, 1):
        a, b = P(55 * L, side * 52 * L), P(20 * L, side * 52 * L)
        tip = P(40 * L, side * (80 + rng.uniform(6, 14)) * L)
        legs |= _polyline_mask(h, w, [a, tip, b], rng.uniform(1.5, 2.5) * SS)
    # A closed loop of leg next to the abdomen: a large enclosed pocket.
    loop_c = P(-150 * L, -125 * L)
    loop = np.zeros((h, w), np.uint8)
    cv2.ellipse(loop, (int(loop_c[0]), int(loop_c[1])), (int(70 * L * u), int(55 * L * u)), ang, 0, 360, 1,
                max(int(2.5 * SS), 1))
    legs |= loop
    legs &= 1 - body
    antennae &= 1 - body - legs
    # Hairs: one 4x pixel wide (a quarter of an output pixel), out of the body's outline.
    cnts, _ = cv2.findContours(body, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    outline = np.concatenate([c.reshape(-1, 2) for c in cnts])
    for i in rng.choice(len(outline), 80, replace=False):
        p = outline[i].astype(np.float32)
        d = p - np.array([cx, cy], np.float32)
        d = d / max(np.linalg.norm(d), 1.0)
        ln = rng.uniform(6, 18) * SS
        cv2.line(hairs, tuple(int(v) for v in p), tuple(int(v) for v in p + d * ln), 1, 1)
    hairs &= 1 - body - legs - antennae
    # The wing: a semi-transparent membrane over the abdomen's side, with dark veins.
    wing = _ellipse_mask(h, w, P(-120 * L, 95 * L), (190 * L * u, 60 * L * u), ang + 12)
    veins = np.zeros((h, w), np.uint8)
    root = P(10 * L, 50 * L)
    for t in np.linspace(-0.6, 0.6, 5):
        end = P(-300 * L, (95 + 70 * t) * L)
        cv2.line(veins, tuple(int(v) for v in root), tuple(int(v) for v in end), 1, max(int(1.2 * SS), 1))
    veins &= wing
    wing_only = wing & (1 - body) & (1 - legs)

    if variant == "chroma":
        # A green screen a little behind the specimen: the light from one side casts a soft shadow of
        # the whole specimen onto it, down to half the screen's brightness (not drawn from rng: the
        # other variants' draws stay as they were).
        sil = (body | legs | antennae | hairs | wing).astype(np.float32)
        off = np.float32([[1, 0, 40 * u], [0, 1, 28 * u]])
        cast = cv2.GaussianBlur(cv2.warpAffine(sil, off, (w, h)), (0, 0), 14 * u)
        dome4 = dome4 * (1 - 0.5 * np.clip(cast * 1.4, 0, 1))[:, :, None]
    # Colours at 4x: dome, then the wing membrane over it, legs, body (textured), veins, highlights.
    img = dome4.copy()
    membrane_alpha = rng.uniform(0.25, 0.45)
    tint = np.array([150, 170, 190], np.float32) if variant != "dark" else np.array([20, 25, 35], np.float32)
    wsel = wing_only > 0
    img[wsel] = img[wsel] * (1 - membrane_alpha) + tint * membrane_alpha
    tex = _noise_1f(rng, h // 4, w // 4)
    tex = cv2.resize(tex, (w, h), interpolation=cv2.INTER_LINEAR)
    shade = (0.8 + 0.4 * tex)[:, :, None]
    for m, col in ((legs, leg_col), (antennae, leg_col), (hairs, leg_col * 0.7)):
        img[m > 0] = col
    bsel = body > 0
    img[bsel] = (body_col[None, None, :] * shade)[bsel]
    img[(veins & wing_only) > 0] = leg_col * 0.6
    # Specular highlights: soft bright spots on the body (reaching white).
    spots = np.zeros((h, w), np.float32)
    for c, axes in parts.values():
        for _ in range(2):
            p = c + rng.normal(0, 0.3, 2) * np.array(axes) * u
            cv2.circle(spots, (int(p[0]), int(p[1])), int(rng.uniform(4, 9) * u), 1.0, -1)
    spots = cv2.GaussianBlur(spots, (0, 0), 3 * SS) * bsel
    img = img + (255 - img) * np.clip(spots, 0, 0.95)[:, :, None]
    # A pinhole-sized pale spot on the abdomen, close to the dome's colour (still specimen).
    pc = parts["abdomen"][0] + rng.normal(0, 20, 2) * u
    pin = _ellipse_mask(h, w, pc, (2.0 * SS, 1.6 * SS), 0) & body
    img[pin > 0] = img[pin > 0] * 0.25 + dome4[pin > 0] * 0.75
    # Dust on the dome (not specimen).
    dust = np.zeros((h, w), np.uint8)
    for _ in range(40):
        p = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        cv2.circle(dust, p, int(rng.uniform(0.5, 1.5) * SS / 2) + 1, 1, -1)
    spec_any = body | legs | antennae | hairs | wing
    dust &= 1 - cv2.dilate(spec_any, np.ones((9 * SS, 9 * SS), np.uint8))
    img[dust > 0] = img[dust > 0] * 0.45

    # Camera: blur (at 4x), reduction by area, noise, 8 bits.
    sigma = rng.uniform(0.5, 0.9) * SS
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigma)
    small = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    small += rng.normal(0, rng.uniform(1.2, 2.5), small.shape).astype(np.float32)
    image = np.clip(np.rint(small), 0, 255).astype(np.uint8)
    cov = cv2.resize(spec_any.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    lab4 = np.zeros((h, w), np.uint8)
    for idx, m in ((5, wing), (4, hairs), (3, antennae), (2, legs), (1, body)):
        lab4[m > 0] = idx
    # Labels by majority: the label of each 4x4 block's most frequent part, via per-label area.
    votes = np.stack([cv2.resize((lab4 == i).astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
                      for i in range(len(LABELS))])
    labels = votes.argmax(axis=0).astype(np.uint8)
    op4 = np.where(wing_only > 0, np.float32(membrane_alpha), np.float32(0.0))
    op4[(body | legs | antennae | hairs | (veins & wing_only)) > 0] = 1.0
    opacity = cv2.resize(cv2.GaussianBlur(op4, (0, 0), sigma), (W, H), interpolation=cv2.INTER_AREA)
    bare = cv2.resize(((wing_only > 0) & ~((veins & wing_only) > 0)).astype(np.float32), (W, H),
                      interpolation=cv2.INTER_AREA)
    return IndependentView(image, cov.astype(np.float32), labels, variant, seed, opacity, bare)


def enclosed_background(truth: np.ndarray, clear_px: float = 1.0) -> np.ndarray:
    """Truth background not reachable from the frame's border through background (4-connected),
    more than ``clear_px`` from the specimen (pixels next to it are a matter of blur)."""
    bg = (truth == 0).astype(np.uint8)
    n, labels = cv2.connectedComponents(bg, connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    enclosed = ~np.isin(labels, border) & (bg > 0)
    return enclosed & (cv2.distanceTransform(bg, cv2.DIST_L2, 5) > clear_px)


if __name__ == "__main__":  # write a few views to look at
    import sys
    from pathlib import Path

    out = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/independent_masks")
    out.mkdir(parents=True, exist_ok=True)
    for s in range(3):
        v = make_view(s)
        cv2.imwrite(str(out / f"view{s}_{v.variant}.png"), cv2.cvtColor(v.image, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / f"view{s}_truth.png"), (v.coverage * 255).astype(np.uint8))
        print(s, v.variant, "coverage", round(float(v.truth.mean()), 4), "enclosed px", int(enclosed_background(v.truth).sum()))
