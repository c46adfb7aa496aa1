"""docs/img/masking-matting.jpg: a cut-out's outline, hard against soft alpha, composited on a new background.

    .venv/bin/python docs/make_matting_figure.py

A view of the independent mask world (benchmarks/independent_masks.py, drawn without scant's own
renderer): its image, then the cut-out with the binary mask as alpha and with the soft alpha
(scant_core/masking/matting.py), both over saturated green, enlarged 6x without smoothing so the
pixels show; the last panel is the true opacity composited the same way.
"""

import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from independent_masks import make_view  # noqa: E402

from scant_core.masking import mask_image  # noqa: E402
from scant_core.masking.matting import soft_alpha  # noqa: E402


def main(out: Path = ROOT / "docs" / "img" / "masking-matting.jpg") -> None:
    v = make_view(2000, (800, 600))
    mask = mask_image(v.image).mask
    alpha, colour = soft_alpha(v.image, mask)
    green = np.array([40, 200, 60], np.float32)

    def over(rgb, a):
        return (rgb.astype(np.float32) * a[..., None] + green * (1 - a[..., None])).astype(np.uint8)

    # A window on the outline with legs: where the band is longest inside a 70 x 50 px crop.
    band = (cv2.dilate(mask, np.ones((3, 3), np.uint8)) > 0) & (cv2.erode(mask, np.ones((3, 3), np.uint8)) == 0)
    score = cv2.boxFilter(band.astype(np.float32), -1, (70, 50), normalize=False)
    y, x = np.unravel_index(np.argmax(score), score.shape)
    y0, x0 = max(y - 25, 0), max(x - 35, 0)
    crop = lambda a: a[y0:y0 + 50, x0:x0 + 70]  # noqa: E731
    panels = [crop(v.image), crop(over(v.image, (mask > 0).astype(np.float32))), crop(over(colour, alpha)),
              crop(over(v.image, np.clip(v.opacity, 0, 1)))]
    big = [cv2.resize(p, None, fx=6, fy=6, interpolation=cv2.INTER_NEAREST) for p in panels]
    names = ["image", "hard mask as alpha", "soft alpha (scant)", "true opacity"]
    for b, n in zip(big, names):
        cv2.putText(b, n, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
    gap = np.full((big[0].shape[0], 6, 3), 255, np.uint8)
    row = np.hstack(sum(([b, gap] for b in big), [])[:-1])
    cv2.imwrite(str(out), cv2.cvtColor(row, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
