"""The add-on's settings: one PointerProperty on the scene (``scene.scant``), and its runtime state.

What the user sets (the project, the plan, the camera, the clean-up options) lives on the scene: it is
saved with the .blend and undone with Ctrl-Z. What the add-on is doing (the status line, scanning,
progress, the log, live view, the axes' positions) lives on the window manager (``SCANT_PG_runtime``),
which Blender neither saves nor undoes: a .blend saved mid-scan does not reopen "scanning", and Ctrl-Z
does not rewind a progress bar. ``scene.scant.status`` and the other runtime names still read and write
through to it, so operators keep one settings object.
"""

import bpy

BACKENDS = [("simulated", "Simulated", "The synthetic scanner (no hardware)"),
            ("gphoto2", "DSLR (gphoto2)", "A camera libgphoto2 drives over USB"),
            ("opencv", "UVC (OpenCV)", "A USB video-class camera through OpenCV"),
            ("spinnaker", "FLIR Spinnaker", "A FLIR machine-vision camera (rotpy)")]


class SCANT_PG_settings(bpy.types.PropertyGroup):
    # Project
    project_dir: bpy.props.StringProperty(
        name="Project", subtype="DIR_PATH", description="Scan project folder (holds scan.yaml)"
    )
    project_name: bpy.props.StringProperty(name="Name")
    views: bpy.props.IntProperty(name="Views", description="Views in the scan plan", min=0)
    slices: bpy.props.IntProperty(name="Slices", description="Focus slices per view", min=0)
    captures: bpy.props.IntProperty(name="Captures", description="Captures listed in manifest.jsonl", min=0)
    preset_path: bpy.props.StringProperty(name="Preset", subtype="FILE_PATH",
                                          description="A scan.yaml to load settings from or save them to")

    # Camera
    backend: bpy.props.EnumProperty(name="Backend", items=BACKENDS, default="simulated")
    exposure_us: bpy.props.FloatProperty(name="Exposure (µs)", min=1.0, max=60e6, default=20000.0)
    gain_db: bpy.props.FloatProperty(name="Gain (dB)", min=0.0, max=48.0, default=0.0)
    wb_red: bpy.props.FloatProperty(name="WB red", min=0.01, max=8.0, default=1.0)
    wb_blue: bpy.props.FloatProperty(name="WB blue", min=0.01, max=8.0, default=1.0)

    # Live view
    live_interval: bpy.props.FloatProperty(name="Interval (s)", min=0.05, max=10.0, default=0.5)
    highlight_overexposed: bpy.props.BoolProperty(name="Highlight overexposure", default=True)

    # Stepper control
    target_x: bpy.props.FloatProperty(name="X (°)", default=0.0)
    target_y: bpy.props.FloatProperty(name="Y (°)", default=0.0)
    target_z: bpy.props.FloatProperty(name="Z (mm)", default=-50.0)

    # Scanner setup
    x_min: bpy.props.FloatProperty(name="X min", default=-30.0)
    x_max: bpy.props.FloatProperty(name="X max", default=30.0)
    x_step: bpy.props.FloatProperty(name="X step", default=30.0, min=0.01)
    y_min: bpy.props.FloatProperty(name="Y min", default=0.0)
    y_max: bpy.props.FloatProperty(name="Y max", default=360.0)
    y_step: bpy.props.FloatProperty(name="Y step", default=45.0, min=0.01)
    z_min: bpy.props.FloatProperty(name="Z min", default=-64.0)
    z_max: bpy.props.FloatProperty(name="Z max", default=-36.0)
    z_step: bpy.props.FloatProperty(name="Z step", default=2.8, min=0.001)
    stack: bpy.props.BoolProperty(name="Stack while scanning", default=True)
    drop_blurred: bpy.props.BoolProperty(name="Drop blurred slices", default=True)
    mask: bpy.props.BoolProperty(name="Mask", default=True)

    # Post-processing
    view: bpy.props.StringProperty(name="View", description="A scan view, e.g. x+000.0_y+045.0")
    pin_max_radius: bpy.props.FloatProperty(name="Max pin radius (mm)", min=0.05, max=5.0, default=0.75)
    fill_mode: bpy.props.EnumProperty(name="Fill", items=[
        ("centre", "Collapse to centre", "Fan each hole to its centre"),
        ("fill", "Fill", "One face per hole, triangulated")], default="fill")
    smooth_method: bpy.props.EnumProperty(name="Method", items=[
        ("taubin", "Taubin", "Lambda/mu smoothing: no shrinkage"),
        ("laplacian", "Laplacian", "Laplacian with volume preservation")], default="taubin")
    smooth_iterations: bpy.props.IntProperty(name="Iterations", min=1, max=500, default=10)
    smooth_factor: bpy.props.FloatProperty(name="Factor", min=0.01, max=1.0, default=0.5)
    smooth_selected: bpy.props.BoolProperty(name="Selected only")
    wing_crop: bpy.props.IntVectorProperty(name="Wing crop", size=4, min=0,
                                          description="x0, y0, x1, y1 in the view's pixels")
    wing_remove: bpy.props.BoolProperty(name="Remove wing fragments", default=False)
    wing_orient: bpy.props.EnumProperty(name="Orientation", items=[
        ("fit", "Fit to the wing", "The plane of the reconstructed membrane: right from every view"),
        ("view", "Face the view", "Perpendicular to the source view: needs no reconstructed wing")], default="fit")
    bone: bpy.props.StringProperty(name="Bone", default="abdomen")
    gauge_nominal: bpy.props.StringProperty(name="Nominal steps (mm)", default="",
                                            description="Comma-separated; empty: from the synthetic scene's "
                                            "ground truth (with 'Synthetic ground truth')")
    use_ground_truth: bpy.props.BoolProperty(
        name="Synthetic ground truth", default=False,
        description="Rig Specimen and Gauge Steps take joints and tread tops from a synthetic project's "
        "ground_truth/ when none are marked. For benchmarks and tests only: a real scan has no truth")
    area_mm2: bpy.props.FloatProperty(name="Area (mm²)")
    volume_mm3: bpy.props.FloatProperty(name="Volume (mm³)")
    distance_mm: bpy.props.FloatProperty(name="Distance (mm)")
    render_samples: bpy.props.IntProperty(name="Samples", min=1, max=4096, default=32)
    render_path: bpy.props.StringProperty(name="Render", subtype="FILE_PATH", default="//inspection.png")
    turntable_frames: bpy.props.IntProperty(name="Frames", min=8, max=3600, default=120)


class SCANT_PG_runtime(bpy.types.PropertyGroup):
    """Runtime state (``window_manager.scant_runtime``): not saved with the file, not undone."""

    status: bpy.props.StringProperty(name="Status")
    live: bpy.props.BoolProperty(name="Live", description="Refresh the live image on a timer")
    focus_score: bpy.props.FloatProperty(name="Focus")
    overexposed_fraction: bpy.props.FloatProperty(name="Overexposed", subtype="FACTOR", min=0.0, max=1.0)
    pos_x: bpy.props.FloatProperty(name="X")
    pos_y: bpy.props.FloatProperty(name="Y")
    pos_z: bpy.props.FloatProperty(name="Z")
    homed: bpy.props.BoolProperty(name="Homed")
    scanning: bpy.props.BoolProperty(name="Scanning")
    progress: bpy.props.FloatProperty(name="Progress", subtype="PERCENTAGE", min=0.0, max=100.0)
    log: bpy.props.StringProperty(name="Log", description="The scan log (last lines)")
    job: bpy.props.StringProperty(name="Job", description="The long operation under way (Esc cancels it)")


RUNTIME = tuple(SCANT_PG_runtime.__annotations__)


def _through_to_runtime(name: str) -> property:
    def get(self):
        return getattr(bpy.context.window_manager.scant_runtime, name)

    def set(self, value):
        setattr(bpy.context.window_manager.scant_runtime, name, value)

    return property(get, set, doc=f"window_manager.scant_runtime.{name} (runtime state, not saved)")


for _name in RUNTIME:
    setattr(SCANT_PG_settings, _name, _through_to_runtime(_name))

CLASSES = [SCANT_PG_runtime, SCANT_PG_settings]
