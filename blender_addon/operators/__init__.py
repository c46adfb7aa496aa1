"""Operators: one module per task; each module lists its classes in CLASSES."""

from . import animate, landmarks, postprocess, process, project, scanning, turntable, wing

CLASSES = [*project.CLASSES, *scanning.CLASSES, *postprocess.CLASSES, *animate.CLASSES, *landmarks.CLASSES,
           *turntable.CLASSES, *wing.CLASSES, *process.CLASSES]
