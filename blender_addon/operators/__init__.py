"""Operators: one module per task; each module lists its classes in CLASSES."""

from . import project

CLASSES = [*project.CLASSES]
