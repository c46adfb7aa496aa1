"""Synthetic scanner: procedural specimens rendered with real depth of field, with ground truth."""
from .camera import Capture, SyntheticCamera, Trace
from .specimen import Material, Specimen, make_arthropod, make_gauge_blocks, make_scene

__all__ = ["Capture", "Material", "Specimen", "SyntheticCamera", "Trace", "make_arthropod", "make_gauge_blocks", "make_scene"]
