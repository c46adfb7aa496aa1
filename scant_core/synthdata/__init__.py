"""Synthetic labelled training images: the label data model and its writers (COCO, YOLO, DeepLabCut).

The writers are plain functions on ``Sample`` lists (no Blender): ``write_coco``, ``write_yolo``,
``write_dlc``. ``generate.generate`` (``scant synth-data``) renders the samples from rigged specimens
in a Blender subprocess on Dask and calls them (docs/synthetic-data.md).
"""

from .coco import encode_mask, write_coco
from .dlc import write_dlc
from .labels import NOT_LABELLED, OCCLUDED, VISIBLE, Camera, Category, Instance, LabelError, Sample
from .yolo import mask_polygon, write_yolo

__all__ = ["Camera", "Category", "Instance", "LabelError", "NOT_LABELLED", "OCCLUDED", "Sample", "VISIBLE",
           "encode_mask", "mask_polygon", "write_coco", "write_dlc", "write_yolo"]
