"""What a stack is fused with and what comes out: the options, the per-slice record, the result
and the one error the stacker raises."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np


class StackingError(ValueError):
    """A stack that cannot be fused; the message says why."""


@dataclass
class StackOptions:
    drop_blurred: bool = True
    sharpness_threshold: float | None = None  # None: derived from the stack's own scores
    align: bool = True
    correct_exposure: bool = True
    reference: int | None = None  # index of the slice whose frame the output is in; None: the middle kept slice
    focus_sigma: float = 2.0  # px; smoothing of the focus energy
    align_width: int = 1400  # px; the finest alignment level is at most this wide
    pyramid_levels: int | None = None  # None: down to about 32 px
    workers: int = 2
    # Known scale from each slice's in-focus plane to the reference slice's image, about the image
    # centre (from the scanner geometry; see magnifications_for_stack). With a camera moving along
    # its axis, a global fit between slices compromises between depths; the focus plane's own
    # scale is exact. Requires ``reference``.
    magnifications: Sequence[float] | None = None
    # How the focus moved between slices, which decides how per-step scales compose (generic path):
    # "rail": the camera (or specimen) moved along the optical axis with the focus distance fixed,
    #   as on this scanner's Z slider and on macro rails. A slice's in-focus plane is then u_f in
    #   front of its own camera, and its scale into the reference image is u_f / (u_f + D_ref - D_k):
    #   neighbour steps add up in 1/s - 1, not in s. Multiplying them (what a plain chain does)
    #   is off by (n * step / u_f)^2, which at a 10 % magnification change is several pixels.
    # "lens": the focus ring moved (focus breathing): a plain chain of products.
    # "auto": chosen per stack from the chain itself (alignment.choose_motion): the model under
    #   which the per-slice magnification changes by equal steps; rail where the two agree.
    motion: str = "auto"
    # Alignment runs on the images minus their Gaussian blur at this sigma (alignment-scale px): the
    # in-focus detail then drives each step, not the defocused content at other depths, whose
    # scale differs (2 MP x 30: mean per-step scale error 5.6 % -> 2.2 %, worst 37 % -> 8 %). 0: raw.
    align_highpass_sigma: float = 3.0
    # Scale of the focus-energy and index maps; None: 0.5 for frames 3000 px wide or more, else 1.
    energy_scale: float | None = None
    # The transform between slices (generic path): "similarity" (isotropic scale, rotation,
    # shift: what a camera on a rail or a focusing lens does) or "affine" (also shear and x/y
    # scales apart, which on a real stack only soak up noise: 0.07 % between x and y at 20 MP).
    align_model: str = "similarity"
    # Each step refined at full resolution, in windows where the slice is sharp, when the
    # alignment images are reduced (frames wider than align_width): chained over 30 slices, a
    # quarter-resolution step's error added up to 2 px at the corners of a 20 MP frame.
    align_refine: bool = True
    # Where no slice has detail above the noise (the dome behind a specimen), the output's finest
    # pyramid level is the chosen slice's noise alone: it is faded out there (see blend).
    flat_denoise: bool = True

    def __post_init__(self):
        if self.energy_scale is not None and not 0.1 <= self.energy_scale <= 1.0:
            raise StackingError(f"stacking energy_scale {self.energy_scale}: use a value from 0.1 to 1 (or none)")
        if self.align_model not in ("similarity", "affine"):
            raise StackingError(f"stacking align_model {self.align_model!r}: use 'similarity' or 'affine'")
        if self.motion not in ("auto", "rail", "lens"):
            raise StackingError(f"stacking motion {self.motion!r}: use 'auto' (chosen from the stack), 'rail' (camera "
                                "or specimen moved along the axis) or 'lens' (the focus ring turned)")


@dataclass
class SliceRecord:
    index: int
    source: str
    score: float | None = None
    noise_floor: float | None = None
    kept: bool = False
    reason: str | None = None
    transform: list | None = None  # 2x3, this slice -> reference frame (full-res px); None: not in the output
    gain: float = 1.0
    offset: float = 0.0


@dataclass
class StackResult:
    edof: np.ndarray
    depth: np.ndarray  # uint8/uint16 index of the source slice per pixel (into the input list)
    slices: list[SliceRecord]
    reference: int
    common_rect: tuple[int, int, int, int] | None  # x, y, w, h covered by every kept slice
    timings: dict = field(default_factory=dict)
    threshold: float | None = None
    passed_through: bool = False
    motion: dict | None = None  # the composition used and, with motion "auto", why (choose_motion)

    @property
    def kept(self) -> list[int]:
        return [s.index for s in self.slices if s.kept]

    def record(self) -> dict:
        return {
            "reference": self.reference, "threshold": self.threshold, "passed_through": self.passed_through,
            "common_rect": self.common_rect, "motion": self.motion,
            "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
            "slices": [asdict(s) for s in self.slices],
        }
