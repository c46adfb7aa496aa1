"""Operators: one module per task; each module lists its classes in CLASSES."""

from . import animate, export, landmarks, postprocess, process, project, rig, scanning, synthdata, turntable, wing
from . import import_project

CLASSES = [*project.CLASSES, *scanning.CLASSES, *postprocess.CLASSES, *animate.CLASSES, *rig.CLASSES,
           *synthdata.CLASSES, *turntable.CLASSES, *export.CLASSES,
           *landmarks.CLASSES, *wing.CLASSES, *process.CLASSES, *import_project.CLASSES]
