"""Operators: one module per task; each module lists its classes in CLASSES."""

from . import animate, landmarks, postprocess, process, project, rig, scanning, synthdata, turntable, wing

CLASSES = [*project.CLASSES, *scanning.CLASSES, *postprocess.CLASSES, *animate.CLASSES, *landmarks.CLASSES,
           *turntable.CLASSES, *wing.CLASSES, *process.CLASSES,
           *synthdata.CLASSES, *rig.CLASSES]
