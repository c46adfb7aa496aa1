"""Background removal: masks, alpha cut-outs; see docs/masking.md."""

from .background import Background, fit_background, relative_distance
from .edges import EdgeForest, edge_features
from .segment import MaskOptions, MaskResult, mask_image, to_uint8, write_cutouts

__all__ = ["Background", "fit_background", "relative_distance", "EdgeForest", "edge_features", "MaskOptions",
           "MaskResult", "mask_image", "to_uint8", "write_cutouts"]
