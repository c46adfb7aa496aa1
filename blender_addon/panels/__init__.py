"""Panels: layout only; every button calls an operator."""

from . import project

CLASSES = [*project.CLASSES]
