"""Post-processing operators: each calls one plain function and reports.

Per-invocation parameters (pin radius, hole filling, smoothing, render size and samples, gauge options)
are operator properties, starting from the Model panel's scene settings (``scene_defaults``), so F9
adjusts the last clean-up step. Remove Pin, Rig Specimen, Measure, Gauge Steps and Render Inspection run off
the main thread when pressed (a progress bar, Esc cancels); Measure and Gauge Steps write files and have no undo.
"""

import time
from pathlib import Path

import bpy

from scant_core.project import ProjectPaths

from .. import jobs
from ..postprocess import lighting, measure, mesh, rig, scene, wing
from ..properties import SCANT_PG_settings
from .base import (BackgroundOperator, ScantOperator, disabled, poll_mesh, poll_no_job, poll_project)

# Operator properties as module constants (pyflakes reads the strings inside annotations as names); the
# scene's own definitions where an operator property starts from a scene setting, so both stay alike.
_SETTING = SCANT_PG_settings.__annotations__
_PIN_RADIUS = _SETTING["pin_max_radius"]
_FILL = _SETTING["fill_mode"]
_FILL_PIN = bpy.props.EnumProperty(name="Close the cut", items=[
    ("centre", "Collapse to centre", "Fan each cut to its centre, flush with the body"),
    ("fill", "Fill", "One face per cut, triangulated"),
    ("none", "Leave open", "Do not close the cut (Fill Holes later)")], default="fill")
_MAX_SIDES = bpy.props.IntProperty(name="Largest hole (edges)", default=0, min=0,
                                   description="Leave holes with more edges than this open (0: fill all)")
_SMOOTH_METHOD = _SETTING["smooth_method"]
_SMOOTH_ITERATIONS = _SETTING["smooth_iterations"]
_SMOOTH_FACTOR = _SETTING["smooth_factor"]
_SMOOTH_SELECTED = _SETTING["smooth_selected"]
_BONE = _SETTING["bone"]
_GAUGE_NOMINAL = _SETTING["gauge_nominal"]
_GROUND_TRUTH = _SETTING["use_ground_truth"]
_RIG_PITCH = bpy.props.FloatProperty(name="Voxel size (mm)", default=0.0, min=0.0, soft_max=0.5, precision=3,
                                     description="Of the automatic rig; 0: the specimen's longest extent / 280")
_SAMPLES = _SETTING["render_samples"]
_RENDER_PATH = _SETTING["render_path"]
_PERCENT = bpy.props.IntProperty(name="Size (%)", default=100, min=1, max=100, subtype="PERCENTAGE",
                                 description="Of the scan images' size (smaller renders much faster)")
_FRAMES = _SETTING["turntable_frames"]
_DISTANCE_NAME = bpy.props.StringProperty(
    name="Distance name", default="distance",
    description="What the distance between the two selected vertices measures (e.g. pronotum_width)")


def _poll_view_camera(cls, context) -> bool:
    s = context.scene.scant
    if not any("scant_view" in o for o in bpy.data.objects):
        return disabled(cls, "import the scan's cameras first (Import Scan)")
    if not s.view or bpy.data.objects.get(f"cam {s.view}") is None:
        return disabled(cls, "choose the view (a scan camera's name after 'cam ')")
    return True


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

    @classmethod
    def poll(cls, context):
        return poll_project(cls, context) and (context.mode == "OBJECT" or disabled(cls, "switch to Object Mode"))

    def run(self, context, s):
        project = _project(s)
        obj = scene.import_model(project)
        cams = scene.import_cameras(project)
        scene.select_only(obj, context.view_layer)
        if cams and not s.view:
            s.view = cams[0]["scant_view"]
        return f"imported {obj.name} ({len(obj.data.vertices)} vertices) and {len(cams)} cameras"


def pin_removal_job(obj, max_radius_mm: float, fill: str) -> jobs.ThreadJob:
    """Remove Pin as a job: the mesh's arrays read here, the pin found and cut off them on a worker
    thread (``find_pin``, ``cut_pin_arrays``: numpy only), the cut mesh swapped in when the job
    finishes, on the main thread (a few tens of ms). Cancelled, the mesh is untouched."""
    from scant_core.postprocess.pin import PinOptions, find_pin
    from scant_core.postprocess.pin_cut import cut_pin_arrays

    obj = mesh.require_mesh(obj)
    bmesh_cut = bool(obj.data.shape_keys)  # shape keys: the arrays do not carry them, bmesh cuts there
    arrays = mesh.read_mesh_arrays(obj)
    name, n_verts = obj.name, len(arrays.vertices)
    close = fill != "none"

    def work():
        pin = find_pin(arrays.vertices, arrays.faces, PinOptions(max_radius_mm=max_radius_mm))
        return pin, None if bmesh_cut else cut_pin_arrays(arrays, pin, fill=close)

    def apply(found):
        pin, cut = found
        target = bpy.data.objects.get(name)
        if target is None or target.type != "MESH" or len(target.data.vertices) != n_verts:
            raise mesh.PostprocessError(f"{name} changed while its pin was being found: run Remove Pin again")
        target = mesh.require_mesh(target)
        res = (mesh.cut_pin(target, pin, fill=fill if close else None) if cut is None
               else mesh.cut_pin_result(target, cut, pin))
        _log_step(target, "remove_pin")
        msg = (f"pin (radius {res.pin.radius_mm:.3f} mm) cut flush with the body at {len(res.pin.cuts)} "
               f"place(s): {res.removed_vertices} vertices removed, {res.holes_filled} hole(s) closed; "
               f"watertight: {'yes' if res.watertight else 'no'}")
        if res.holes_left:
            msg += "; left open: " + "; ".join(res.holes_left[:2])
        return msg

    return jobs.ThreadJob("removing the pin", work, apply)


class SCANT_OT_remove_pin(BackgroundOperator, bpy.types.Operator):
    """Find the mounting pin along the yaw axis, cut it where it enters the body, delete it, close the cut (Esc cancels)"""

    bl_idname = "scant.remove_pin"
    bl_label = "Remove Pin"

    max_radius: _PIN_RADIUS
    fill: _FILL_PIN
    scene_defaults = {"max_radius": "pin_max_radius"}

    @classmethod
    def poll(cls, context):
        return poll_mesh(cls, context) and poll_no_job(cls, context)

    def start_job(self, context, s):
        return pin_removal_job(context.active_object, self.max_radius, self.fill)


class SCANT_OT_fill_holes(ScantOperator, bpy.types.Operator):
    """Close every hole of the active mesh"""

    bl_idname = "scant.fill_holes"
    bl_label = "Fill Holes"

    mode: _FILL
    max_sides: _MAX_SIDES
    scene_defaults = {"mode": "fill_mode"}

    @classmethod
    def poll(cls, context):
        return poll_mesh(cls, context) and poll_no_job(cls, context)

    def run(self, context, s):
        obj = mesh.require_mesh(context.active_object)
        res = mesh.fill_holes_report(obj, self.mode, self.max_sides)
        _log_step(obj, "fill_holes")
        return res.summary()


class SCANT_OT_smooth(ScantOperator, bpy.types.Operator):
    """Smooth the active mesh (or its selected vertices) without shrinking it"""

    bl_idname = "scant.smooth"
    bl_label = "Smooth"

    method: _SMOOTH_METHOD
    iterations: _SMOOTH_ITERATIONS
    factor: _SMOOTH_FACTOR
    selected_only: _SMOOTH_SELECTED
    scene_defaults = {"method": "smooth_method", "iterations": "smooth_iterations", "factor": "smooth_factor",
                      "selected_only": "smooth_selected"}

    @classmethod
    def poll(cls, context):
        return poll_mesh(cls, context, edit_mode=True) and poll_no_job(cls, context)

    def run(self, context, s):
        n = mesh.smooth(mesh.require_mesh(context.active_object), self.method, self.iterations, self.factor,
                        self.selected_only)
        _log_step(context.active_object, f"smooth_{self.method}_{self.iterations}")
        return f"{self.method} smoothing: {n} vertices, {self.iterations} iterations"


class SCANT_OT_wing_plane(ScantOperator, bpy.types.Operator):
    """Make a transparent, textured plane for a wing from the chosen view's cut-out (crop x0 y0 x1 y1)"""

    bl_idname = "scant.wing_plane"
    bl_label = "Wing Plane"

    @classmethod
    def poll(cls, context):
        return (poll_project(cls, context) and (bool(context.scene.scant.view) or disabled(
            cls, "choose the view the wing is seen best in")) and (
            context.mode == "OBJECT" or disabled(cls, "switch to Object Mode")))

    def run(self, context, s):
        if not s.view:
            raise mesh.PostprocessError("choose the view the wing is seen best in")
        x0, y0, x1, y1 = s.wing_crop
        target = context.active_object if context.active_object and context.active_object.type == "MESH" else None
        res = wing.create_wing_plane(_project(s), s.view, crop=(x0, y0, x1, y1), mesh_obj=target,
                                     remove_vertices=s.wing_remove, orient=s.wing_orient if target else "view")
        return f"{res.obj.name}: {res.crop[2] - res.crop[0]}x{res.crop[3] - res.crop[1]} px at {res.depth_mm:.1f} mm" + (
            f", {res.removed_vertices} wing vertices removed" if s.wing_remove else "")


def rig_specimen_job(context, use_ground_truth: bool = False, pitch_mm: float = 0.0) -> jobs.ThreadJob:
    """Rig Specimen as a job. With an armature selected: bind the active mesh to it (each vertex to its
    nearest bone). Otherwise, by default, the automatic rig from the mesh's own shape (Auto Rig's job;
    a real scan has nothing else). ``use_ground_truth``: a synthetic project's true joints and segments,
    for benchmarks and tests only; a project without ``ground_truth/`` is refused in one line. The
    inputs are read here, the bones and the binding computed on a worker thread, the armature built
    and bound on the main thread when it is done; cancelled, the specimen stays as it was."""
    from scant_core.postprocess.rig import assign_bones

    from .rig import auto_rig_job

    obj = mesh.require_mesh(context.active_object)
    arm = next((o for o in context.selected_objects if o.type == "ARMATURE"), None)
    if arm is None and not use_ground_truth:
        return auto_rig_job(obj, pitch_mm)
    name, n_verts = obj.name, len(obj.data.vertices)
    world = rig.world_vertices(obj)

    def target():
        found = bpy.data.objects.get(name)
        if found is None or found.type != "MESH" or len(found.data.vertices) != n_verts:
            raise mesh.PostprocessError(f"{name} changed while it was being rigged: run Rig Specimen again")
        return found

    if arm is not None:
        bones, arm_name = rig.armature_bones(arm), arm.name

        def bind(index):
            armature = bpy.data.objects.get(arm_name)
            if armature is None:
                raise mesh.PostprocessError(f"{arm_name} was deleted while {name} was being bound: bind again")
            counts = rig.bind_rigid(target(), armature, bones, index)
            return f"{name} bound to {arm_name}: {len(counts)} bones, every vertex bound to one"

        return jobs.ThreadJob(f"binding {name}", lambda: assign_bones(world, bones), bind)

    joints, truth = rig.truth_rig_inputs(_project(context.scene.scant))  # refused here on a real scan

    def apply(result):
        bones, index = result
        obj = target()
        rig.drop_automatic_rig(obj)  # re-rigging replaces the earlier automatic rig
        armature = rig.build_armature(bones)
        counts = rig.bind_rigid(obj, armature, bones, index)
        scene.select_only(obj)
        return (f"{armature.name}: {len(counts)} bones from the synthetic ground truth's joints "
                "(benchmarks and tests; a real scan: untick 'Synthetic ground truth')")

    return jobs.ThreadJob(f"rigging {name} (ground truth)", lambda: rig.rig_bones(world, joints, truth=truth), apply)


class SCANT_OT_rig_specimen(BackgroundOperator, bpy.types.Operator):
    """Rig the specimen from its own shape (as Auto Rig), or bind it to the selected armature; 'Synthetic ground truth': a synthetic scan's true joints, for benchmarks and tests only (Esc cancels)"""

    bl_idname = "scant.rig_specimen"
    bl_label = "Rig Specimen"

    use_ground_truth: _GROUND_TRUTH
    pitch_mm: _RIG_PITCH
    scene_defaults = {"use_ground_truth": "use_ground_truth"}

    @classmethod
    def poll(cls, context):
        if not (poll_mesh(cls, context) and poll_no_job(cls, context)):
            return False
        s = context.scene.scant
        if not s.use_ground_truth or any(o.type == "ARMATURE" for o in context.selected_objects):
            return True
        if not s.project_dir:
            return disabled(cls, "'Synthetic ground truth' reads a synthetic project's joints: open it, or untick "
                                 "it to rig the specimen from its shape")
        return rig.has_ground_truth(bpy.path.abspath(s.project_dir)) or disabled(
            cls, "this project has no ground truth (a real scan): untick 'Synthetic ground truth' to rig the "
                 "specimen from its shape")

    def start_job(self, context, s):
        return rig_specimen_job(context, self.use_ground_truth, self.pitch_mm)


class SCANT_OT_straighten(ScantOperator, bpy.types.Operator):
    """Pose the named bone along its parent's axis (straighten a curled abdomen)"""

    bl_idname = "scant.straighten"
    bl_label = "Straighten Segment"

    bone: _BONE
    scene_defaults = {"bone": "bone"}

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        arm = obj if obj and obj.type == "ARMATURE" else (obj.parent if obj else None)
        if arm is None or arm.type != "ARMATURE":
            return disabled(cls, "select the rigged specimen or its armature (rig it first)")
        return True

    def run(self, context, s):
        obj = context.active_object
        arm = obj if obj and obj.type == "ARMATURE" else (obj.parent if obj else None)
        rig.straighten(arm, self.bone)
        return f"{self.bone} posed straight"


def measure_job(context, distance_name: str) -> jobs.ThreadJob:
    """Measure as a job: the posed mesh, its groups and the selection read here; area, volume, the
    per-part morphometry and the CSV on a worker thread; the panel's numbers set when it is done."""
    from scant_core.postprocess.measure import (enclosed_volume, is_closed, is_oriented, morphometry,
                                                surface_area, write_measurements_csv)

    s = context.scene.scant
    obj = mesh.require_mesh(context.active_object)
    v, f = measure.evaluated_arrays(obj)
    if not len(f):
        raise mesh.PostprocessError(f"{obj.name}: the mesh has no faces to measure")
    groups = measure.group_vertices(obj, len(v))
    pts = measure.selected_points(obj)
    named = {distance_name or "distance": (pts[0], pts[1])} if len(pts) == 2 else {}
    csv = (Path(bpy.path.abspath(str(ProjectPaths(_project(s)).measurements_csv))), s.project_name or obj.name,
           measure.steps(obj)) if s.project_dir else None

    def work():
        area = surface_area(v, f)
        volume = enclosed_volume(v, f) if is_closed(f) and is_oriented(f) else None
        return area, volume, morphometry(v, f, groups, named)[0] if csv is not None else None

    def apply(result):
        # The CSV is written here, not on the worker: a cancelled job writes nothing.
        area, volume, rows = result
        written = (write_measurements_csv(csv[0], csv[1], rows, steps=csv[2]), rows) if rows is not None else None
        sc = bpy.context.scene.scant
        sc.area_mm2 = area
        sc.volume_mm3 = -1.0 if volume is None else volume  # the panel shows -1 as "not watertight"
        sc.distance_mm = measure.distance_mm(pts[0], pts[1]) if len(pts) == 2 else 0.0
        msg = f"area {area:.2f} mm², " + ("volume: none, the mesh is not watertight (Fill Holes first)"
                                          if volume is None else f"volume {volume:.2f} mm³")
        if written is not None:
            msg += f"; {len(written[1])} rows written to {written[0]}"
        return msg

    return jobs.ThreadJob("measuring", work, apply)


class SCANT_OT_measure(BackgroundOperator, bpy.types.Operator):
    """Measure the mesh as posed (pose and modifiers applied): area, volume (watertight only), body length, per-part sizes, a named distance between two selected vertices; rows replace earlier ones in measurements.csv (Esc cancels)"""

    bl_idname = "scant.measure"
    bl_label = "Measure"
    bl_options = {"REGISTER"}  # writes measurements.csv; a redo must not write it again

    distance_name: _DISTANCE_NAME

    @classmethod
    def poll(cls, context):
        return poll_mesh(cls, context, edit_mode=True) and poll_no_job(cls, context)

    def start_job(self, context, s):
        return measure_job(context, self.distance_name)


def gauge_job(context, nominal_text: str, use_ground_truth: bool) -> jobs.ThreadJob:
    """Gauge Steps as a job: the world vertices and the tread groups (or the normals, for the ground
    truth's treads) read here; the plane fits, the table and the CSV on a worker thread."""
    from scant_core.postprocess.measure import step_rows, write_measurements_csv

    s = context.scene.scant
    obj = mesh.require_mesh(context.active_object)
    try:
        nominal = [float(x) for x in nominal_text.replace(";", ",").split(",") if x.strip()] or None
    except ValueError:
        raise mesh.PostprocessError(f"nominal steps {nominal_text!r}: give millimetres separated by commas") from None
    project = _project(s) if s.project_dir else None
    inputs = measure.gauge_inputs(obj, project, nominal, context.scene, use_ground_truth)
    csv = (ProjectPaths(project).measurements_csv, s.project_name or obj.name) if project is not None else None

    def work():
        return measure.gauge_rows(*inputs)

    def apply(result):
        rows, table = result
        if csv is not None:  # here, not on the worker: a cancelled job writes nothing
            write_measurements_csv(csv[0], csv[1], step_rows(rows))
        print(table)
        text = bpy.data.texts.get("scant gauge steps") or bpy.data.texts.new("scant gauge steps")
        text.from_string(table + "\n")
        worst = max((abs(r.error_um) for r in rows if r.error_um is not None), default=float("nan"))
        return f"{len(rows)} steps measured, worst error {worst:.1f} µm (table in the text 'scant gauge steps')"

    return jobs.ThreadJob("measuring the gauge steps", work, apply)


class SCANT_OT_gauge_table(BackgroundOperator, bpy.types.Operator):
    """Step heights of a gauge-block model by plane fits on the tread tops, as a table (Esc cancels)"""

    bl_idname = "scant.gauge_table"
    bl_label = "Gauge Steps"
    bl_options = {"REGISTER"}  # writes a table and measurements.csv; nothing to undo

    nominal: _GAUGE_NOMINAL
    use_ground_truth: _GROUND_TRUTH
    scene_defaults = {"nominal": "gauge_nominal", "use_ground_truth": "use_ground_truth"}

    @classmethod
    def poll(cls, context):
        return poll_mesh(cls, context) and poll_no_job(cls, context)

    def start_job(self, context, s):
        return gauge_job(context, self.nominal, self.use_ground_truth)


class SCANT_OT_scanner_lighting(ScantOperator, bpy.types.Operator):
    """Recreate the dome, LED rings and diffusers around the chosen view's camera"""

    bl_idname = "scant.scanner_lighting"
    bl_label = "Scanner Lighting"

    @classmethod
    def poll(cls, context):
        return _poll_view_camera(cls, context)

    def run(self, context, s):
        cam = scene.scan_camera(s.view)
        made = lighting.build_scanner_lighting(cam)
        context.scene.camera = cam
        return f"scanner lighting: {len(made)} objects around {cam.name}"


def _show_render(path: Path) -> None:
    """The written render as an image in the file (reloaded when it was there), to look at in an Image Editor."""
    img = bpy.data.images.load(str(path), check_existing=True)
    img.reload()


def inspection_render_job(view: str, path: Path, samples: int, percentage: int) -> jobs.ChildRenderJob:
    """Render Inspection as a job: a child Blender renders a saved copy of the scene; this one stays
    responsive and only loads the image when it is written."""
    cam = scene.scan_camera(view)
    if not bpy.data.collections.get(lighting.COLLECTION):
        lighting.build_scanner_lighting(cam)
    path = Path(bpy.path.abspath(str(path)))
    started = time.monotonic()

    def apply(outputs):
        if not outputs or not outputs[0].exists():
            raise mesh.PostprocessError(f"{path}: the render was not written (disk full or read-only?)")
        _show_render(outputs[0])
        return f"rendered {view} to {outputs[0]} in {time.monotonic() - started:.0f} s"

    return jobs.ChildRenderJob(f"rendering {view}", {"kind": "still", "camera": cam.name, "path": str(path),
                                                     "samples": samples, "percentage": percentage}, apply)


class SCANT_OT_render_inspection(BackgroundOperator, bpy.types.Operator):
    """Render the chosen view with Cycles under the recreated scanner lighting (in the background; Esc cancels)"""

    bl_idname = "scant.render_inspection"
    bl_label = "Render Inspection"
    bl_options = {"REGISTER"}  # writes an image file; a redo must not render again

    samples: _SAMPLES
    filepath: _RENDER_PATH
    percentage: _PERCENT
    scene_defaults = {"samples": "render_samples", "filepath": "render_path"}

    @classmethod
    def poll(cls, context):
        return _poll_view_camera(cls, context) and poll_no_job(cls, context)

    def start_job(self, context, s):
        return inspection_render_job(s.view, Path(self.filepath), self.samples, self.percentage)

    def run(self, context, s):  # a script's call: rendered here and waited for
        cam = scene.scan_camera(s.view)
        if not bpy.data.collections.get(lighting.COLLECTION):
            lighting.build_scanner_lighting(cam)
        path = lighting.render_inspection(cam, self.filepath, samples=self.samples,
                                          resolution_percentage=self.percentage)
        return f"rendered {s.view} to {path}"


class SCANT_OT_turntable(ScantOperator, bpy.types.Operator):
    """Turn the selected objects once about the yaw axis over the set number of frames"""

    bl_idname = "scant.turntable"
    bl_label = "Turntable"

    frames: _FRAMES
    scene_defaults = {"frames": "turntable_frames"}

    @classmethod
    def poll(cls, context):
        if context.mode != "OBJECT":
            return disabled(cls, "switch to Object Mode")
        return any(o.type == "MESH" and not o.get("scant_lighting") for o in context.selected_objects) or disabled(
            cls, "select the specimen's mesh")

    def run(self, context, s):
        objs = [o for o in context.selected_objects if o.type == "MESH" and not o.get("scant_lighting")]
        empty = lighting.setup_turntable(objs, self.frames)
        return f"{empty.name}: {len(objs)} object(s), one turn in {self.frames} frames"


CLASSES = [SCANT_OT_import_scan, SCANT_OT_remove_pin, SCANT_OT_fill_holes, SCANT_OT_smooth, SCANT_OT_wing_plane,
           SCANT_OT_rig_specimen, SCANT_OT_straighten, SCANT_OT_measure, SCANT_OT_gauge_table,
           SCANT_OT_scanner_lighting, SCANT_OT_render_inspection, SCANT_OT_turntable]
