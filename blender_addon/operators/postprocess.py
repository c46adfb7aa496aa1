"""Post-processing operators: each reads the settings, calls one plain function, reports."""

from pathlib import Path

import bpy

from scant_core.project import ProjectPaths

from ..postprocess import lighting, measure, mesh, rig, scene, wing
from .base import ScantOperator


def _project(settings) -> Path:
    if not settings.project_dir:
        raise mesh.PostprocessError("set the scan project folder first (Scanner setup panel)")
    return Path(bpy.path.abspath(settings.project_dir))


def _log_step(obj, step: str) -> None:
    """Record a clean-up step on the object, for the measurement rows (``scant_steps``)."""
    if obj is not None:
        from ..postprocess.measure import add_step

        add_step(obj, step)


class SCANT_OT_import_scan(ScantOperator, bpy.types.Operator):
    """Import the project's model (mm, textured) and its scan cameras with their EDOF images"""

    bl_idname = "scant.import_scan"
    bl_label = "Import Scan"

    def run(self, context, s):
        project = _project(s)
        obj = scene.import_model(project)
        cams = scene.import_cameras(project)
        for o in context.view_layer.objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        if cams and not s.view:
            s.view = cams[0]["scant_view"]
        return f"imported {obj.name} ({len(obj.data.vertices)} vertices) and {len(cams)} cameras"


class SCANT_OT_remove_pin(ScantOperator, bpy.types.Operator):
    """Find the mounting pin along the yaw axis, cut it where it enters the body, delete it, close the cut"""

    bl_idname = "scant.remove_pin"
    bl_label = "Remove Pin"

    def run(self, context, s):
        from scant_core.postprocess.pin import PinOptions

        res = mesh.remove_pin(mesh.require_mesh(context.active_object),
                              PinOptions(max_radius_mm=s.pin_max_radius), fill=s.fill_mode)
        msg = (f"pin (radius {res.pin.radius_mm:.3f} mm) cut flush with the body at {len(res.pin.cuts)} place(s): "
               f"{res.removed_vertices} vertices removed, {res.holes_filled} hole(s) closed; "
               f"watertight: {'yes' if res.watertight else 'no'}")
        if res.holes_left:
            msg += "; left open: " + "; ".join(res.holes_left[:2])
        _log_step(context.active_object, "remove_pin")
        return msg


class SCANT_OT_fill_holes(ScantOperator, bpy.types.Operator):
    """Close every hole of the active mesh"""

    bl_idname = "scant.fill_holes"
    bl_label = "Fill Holes"

    def run(self, context, s):
        obj = mesh.require_mesh(context.active_object)
        res = mesh.fill_holes_report(obj, s.fill_mode)
        _log_step(obj, "fill_holes")
        return res.summary()


class SCANT_OT_smooth(ScantOperator, bpy.types.Operator):
    """Smooth the active mesh (or its selected vertices) without shrinking it"""

    bl_idname = "scant.smooth"
    bl_label = "Smooth"

    def run(self, context, s):
        n = mesh.smooth(mesh.require_mesh(context.active_object), s.smooth_method, s.smooth_iterations,
                        s.smooth_factor, s.smooth_selected)
        _log_step(context.active_object, f"smooth_{s.smooth_method}_{s.smooth_iterations}")
        return f"{s.smooth_method} smoothing: {n} vertices, {s.smooth_iterations} iterations"


class SCANT_OT_wing_plane(ScantOperator, bpy.types.Operator):
    """Make a transparent, textured plane for a wing from the chosen view's cut-out (crop x0 y0 x1 y1)"""

    bl_idname = "scant.wing_plane"
    bl_label = "Wing Plane"

    def run(self, context, s):
        if not s.view:
            raise mesh.PostprocessError("choose the view the wing is seen best in")
        x0, y0, x1, y1 = s.wing_crop
        target = context.active_object if context.active_object and context.active_object.type == "MESH" else None
        res = wing.create_wing_plane(_project(s), s.view, crop=(x0, y0, x1, y1), mesh_obj=target,
                                     remove_vertices=s.wing_remove, orient=s.wing_orient if target else "view")
        return f"{res.obj.name}: {res.crop[2] - res.crop[0]}x{res.crop[3] - res.crop[1]} px at {res.depth_mm:.1f} mm" + (
            f", {res.removed_vertices} wing vertices removed" if s.wing_remove else "")


class SCANT_OT_rig_specimen(ScantOperator, bpy.types.Operator):
    """Rig the specimen: bind it to the selected armature ('Synthetic ground truth': a synthetic scan's true joints)"""

    bl_idname = "scant.rig_specimen"
    bl_label = "Rig Specimen"

    def run(self, context, s):
        obj = mesh.require_mesh(context.active_object)
        arm = next((o for o in context.selected_objects if o.type == "ARMATURE"), None)
        if arm is not None:
            counts = rig.bind_to_armature(obj, arm)
        else:
            arm, counts = rig.rig_specimen(obj, project=_project(s), use_ground_truth=s.use_ground_truth)
        return f"{arm.name}: {len(counts)} bones, every vertex bound to one"


class SCANT_OT_straighten(ScantOperator, bpy.types.Operator):
    """Pose the named bone along its parent's axis (straighten a curled abdomen)"""

    bl_idname = "scant.straighten"
    bl_label = "Straighten Segment"

    def run(self, context, s):
        obj = context.active_object
        arm = obj if obj and obj.type == "ARMATURE" else (obj.parent if obj else None)
        rig.straighten(arm, s.bone)
        return f"{s.bone} posed straight"


class SCANT_OT_measure(ScantOperator, bpy.types.Operator):
    """Measure the mesh as posed (pose and modifiers applied): area, volume (watertight only), body length, per-part sizes, a named distance between two selected vertices; rows replace earlier ones in measurements.csv"""

    bl_idname = "scant.measure"
    bl_label = "Measure"

    distance_name: bpy.props.StringProperty(
        name="Distance name", default="distance",
        description="What the distance between the two selected vertices measures (e.g. pronotum_width)")

    def run(self, context, s):
        obj = mesh.require_mesh(context.active_object)
        area, volume = measure.area_and_volume(obj)
        s.area_mm2 = area
        s.volume_mm3 = -1.0 if volume is None else volume  # the panel shows -1 as "not watertight"
        pts = measure.selected_points(obj)
        s.distance_mm = measure.distance_mm(pts[0], pts[1]) if len(pts) == 2 else 0.0
        msg = f"area {area:.2f} mm², " + ("volume: none, the mesh is not watertight (Fill Holes first)"
                                          if volume is None else f"volume {volume:.2f} mm³")
        if s.project_dir:
            path, rows, _ = measure.export_measurements(obj, ProjectPaths(_project(s)).measurements_csv,
                                                        specimen=s.project_name or obj.name,
                                                        distance_name=self.distance_name)
            msg += f"; {len(rows)} rows written to {path}"
        return msg


class SCANT_OT_gauge_table(ScantOperator, bpy.types.Operator):
    """Step heights of a gauge-block model by plane fits on the tread tops, as a table"""

    bl_idname = "scant.gauge_table"
    bl_label = "Gauge Steps"

    def run(self, context, s):
        obj = mesh.require_mesh(context.active_object)
        nominal = [float(x) for x in s.gauge_nominal.replace(";", ",").split(",") if x.strip()] or None
        project = _project(s) if s.project_dir else None
        rows, table = measure.gauge_table(obj, project, nominal, use_ground_truth=s.use_ground_truth)
        print(table)
        text = bpy.data.texts.get("scant gauge steps") or bpy.data.texts.new("scant gauge steps")
        text.from_string(table + "\n")
        if project is not None:
            from scant_core.postprocess.measure import step_rows, write_measurements_csv

            write_measurements_csv(ProjectPaths(project).measurements_csv, s.project_name or obj.name, step_rows(rows))
        worst = max((abs(r.error_um) for r in rows if r.error_um is not None), default=float("nan"))
        return f"{len(rows)} steps measured, worst error {worst:.1f} µm (table in the text 'scant gauge steps')"


class SCANT_OT_scanner_lighting(ScantOperator, bpy.types.Operator):
    """Recreate the dome, LED rings and diffusers around the chosen view's camera"""

    bl_idname = "scant.scanner_lighting"
    bl_label = "Scanner Lighting"

    def run(self, context, s):
        cam = scene.scan_camera(s.view)
        made = lighting.build_scanner_lighting(cam)
        context.scene.camera = cam
        return f"scanner lighting: {len(made)} objects around {cam.name}"


class SCANT_OT_render_inspection(ScantOperator, bpy.types.Operator):
    """Render the chosen view with Cycles under the recreated scanner lighting"""

    bl_idname = "scant.render_inspection"
    bl_label = "Render Inspection"

    def run(self, context, s):
        cam = scene.scan_camera(s.view)
        if not bpy.data.collections.get(lighting.COLLECTION):
            lighting.build_scanner_lighting(cam)
        path = lighting.render_inspection(cam, s.render_path, samples=s.render_samples)
        return f"rendered {s.view} to {path}"


class SCANT_OT_turntable(ScantOperator, bpy.types.Operator):
    """Turn the selected objects once about the yaw axis over the set number of frames"""

    bl_idname = "scant.turntable"
    bl_label = "Turntable"

    def run(self, context, s):
        objs = [o for o in context.selected_objects if o.type == "MESH" and not o.get("scant_lighting")]
        empty = lighting.setup_turntable(objs, s.turntable_frames)
        return f"{empty.name}: {len(objs)} object(s), one turn in {s.turntable_frames} frames"


CLASSES = [SCANT_OT_import_scan, SCANT_OT_remove_pin, SCANT_OT_fill_holes, SCANT_OT_smooth, SCANT_OT_wing_plane,
           SCANT_OT_rig_specimen, SCANT_OT_straighten, SCANT_OT_measure, SCANT_OT_gauge_table,
           SCANT_OT_scanner_lighting, SCANT_OT_render_inspection, SCANT_OT_turntable]
