"""scant for Blender: a thin UI over scant_core (scanning, processing) plus mesh post-processing.

Layers, as in MolecularNodes: ``properties`` (the one PointerProperty on the
scene), ``operators/`` (thin: read properties, call one scant_core function,
report), ``panels/`` (layout only).
"""

import bpy

from . import operators, panels, properties

CLASSES = [*properties.CLASSES, *operators.CLASSES, *panels.CLASSES]


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.scant = bpy.props.PointerProperty(type=properties.SCANT_PG_settings)
    bpy.types.WindowManager.scant_runtime = bpy.props.PointerProperty(type=properties.SCANT_PG_runtime)
    operators.export.menu_register()  # File › Export › scant specimen
    operators.import_project.menu_register()  # File › Import › scant project


def unregister():
    from . import session

    session.shutdown()  # the scan thread, background jobs, timers and devices: nothing left running
    operators.export.menu_unregister()
    operators.import_project.menu_unregister()
    del bpy.types.Scene.scant
    del bpy.types.WindowManager.scant_runtime
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
