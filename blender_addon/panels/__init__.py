"""Panels: layout only; every button calls an operator. One sidebar tab, "scant"."""

from . import animate, landmarks, postprocess, process, project, rig, scanner, synthdata, turntable, wing

CLASSES = [*project.CLASSES, *scanner.CLASSES, *postprocess.CLASSES, *animate.CLASSES, *rig.CLASSES,
           *synthdata.CLASSES, *turntable.CLASSES, *landmarks.CLASSES, *wing.CLASSES, *process.CLASSES]
