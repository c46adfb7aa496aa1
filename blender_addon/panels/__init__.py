"""Panels: layout only; every button calls an operator. One sidebar tab, "scant"."""

from . import postprocess, project, scanner

CLASSES = [*project.CLASSES, *scanner.CLASSES, *postprocess.CLASSES]
