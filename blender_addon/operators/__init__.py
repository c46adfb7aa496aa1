"""Operators: one module per task; each module lists its classes in CLASSES."""

from . import postprocess, project

CLASSES = [*project.CLASSES, *postprocess.CLASSES]
