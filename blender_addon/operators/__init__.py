"""Operators: one module per task; each module lists its classes in CLASSES."""

from . import animate, export, landmarks, postprocess, process, project, rig, scanning, synthdata, turntable, wing

CLASSES = [*project.CLASSES, *scanning.CLASSES, *postprocess.CLASSES, *animate.CLASSES, *rig.CLASSES,
           *synthdata.CLASSES, *turntable.CLASSES, *export.CLASSES,
           *landmarks.CLASSES, *wing.CLASSES, *process.CLASSES]
