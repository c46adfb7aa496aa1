"""Scanner operators: camera settings, live view, stepper moves, presets, start and abort a scan."""

from pathlib import Path

import bpy
import numpy as np

from .. import session
from .base import ScantOperator, disabled, poll_no_scan, poll_project, scan_running, scant_errors

LIVE_IMAGE = "scant live view"
HISTOGRAM_IMAGE = "scant histogram"


class _HardwareOperator(ScantOperator):
    bl_options = {"REGISTER"}  # moving motors and taking pictures cannot be undone

    @classmethod
    def poll(cls, context):  # the scan has the devices to itself while it runs
        return poll_no_scan(cls, context)


def _redraw() -> None:
    """Redraw the 3D views (the sidebar): timers run without a screen in their context."""
    wm = bpy.context.window_manager
    for window in wm.windows if wm else []:
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


def _show_positions(s, dev) -> None:
    p = dev.scanner.position()
    s.pos_x, s.pos_y, s.pos_z = p.x, p.y, p.z


def _to_image(name: str, rgb: np.ndarray):
    """Put an RGB uint8/uint16 array into a Blender image (created or resized as needed)."""
    h, w = rgb.shape[:2]
    img = bpy.data.images.get(name)
    if img is None or tuple(img.size) != (w, h):
        if img is not None:
            bpy.data.images.remove(img)
        img = bpy.data.images.new(name, w, h, alpha=True)
    top = 65535.0 if rgb.dtype == np.uint16 else 255.0
    px = np.ones((h, w, 4), np.float32)
    px[:, :, :3] = rgb[::-1, :, :3] / top  # Blender images start at the bottom row
    img.pixels.foreach_set(px.ravel())
    img.update()
    img.preview_ensure()
    return img


def histogram_image(hist: np.ndarray, height: int = 64) -> np.ndarray:
    """A small RGB bar chart of a (channels, bins) histogram, log-scaled so the dome does not swamp it."""
    hist = np.atleast_2d(hist).astype(float)
    bins = hist.shape[1]
    out = np.full((height, bins, 3), 24, np.uint8)
    scaled = np.log1p(hist) / max(np.log1p(hist).max(), 1e-9)
    colours = [(230, 60, 60), (60, 200, 60), (70, 110, 240)] if len(hist) == 3 else [(220, 220, 220)]
    for c, col in zip(scaled, colours):
        tops = height - np.round(c * (height - 1)).astype(int)
        for x, t in enumerate(tops):
            out[t:, x] = np.maximum(out[t:, x], np.array(col) // 2)
    return out


def refresh_live_view(s) -> dict:
    """Take a preview frame, show it (overexposure highlighted), its histogram and focus score."""
    from scant_core.liveview import focus_score, histogram, overexposure_mask, overexposure_overlay

    dev = session.devices(s)
    frame = dev.camera.preview()
    img = frame.image
    shown = overexposure_overlay(img) if s.highlight_overexposed else img
    if shown.dtype != np.uint8 and shown.dtype != np.uint16:
        shown = np.clip(shown, 0, 255).astype(np.uint8)
    _to_image(LIVE_IMAGE, shown)
    hist = histogram(img)
    _to_image(HISTOGRAM_IMAGE, histogram_image(hist))
    s.focus_score = focus_score(img)
    s.overexposed_fraction = float(overexposure_mask(img).mean())
    return {"focus": s.focus_score, "overexposed": s.overexposed_fraction, "shape": img.shape}


class SCANT_OT_connect(_HardwareOperator, bpy.types.Operator):
    """Open the stepper drivers and the camera the settings name (the simulated scanner by default)"""

    bl_idname = "scant.connect"
    bl_label = "Connect"

    def run(self, context, s):
        session.close_devices()
        dev = session.devices(s)
        _show_positions(s, dev)
        return f"connected: {dev.camera.info().backend} camera, 3 axes"


class SCANT_OT_disconnect(_HardwareOperator, bpy.types.Operator):
    """De-energise the motors and close the camera"""

    bl_idname = "scant.disconnect"
    bl_label = "Disconnect"

    @classmethod
    def poll(cls, context):
        return poll_no_scan(cls, context) and (session.devices_open() or disabled(cls, "nothing is connected"))

    def run(self, context, s):
        session.close_devices()
        s.homed = False
        return "disconnected"


class SCANT_OT_apply_camera(_HardwareOperator, bpy.types.Operator):
    """Send exposure, gain and white balance to the camera"""

    bl_idname = "scant.apply_camera"
    bl_label = "Apply Camera Settings"

    def run(self, context, s):
        cam = session.devices(s).camera
        # The same entry point as a scan: what the camera cannot set is named, the rest read back.
        applied = cam.apply_settings(session.config_from_settings(s).camera)
        got = applied.values
        s.exposure_us = got.get("exposure_us", s.exposure_us)
        s.gain_db = got.get("gain_db", s.gain_db)
        s.wb_red, s.wb_blue = got.get("white_balance", (s.wb_red, s.wb_blue))
        msg = f"camera: {s.exposure_us:.0f} µs, {s.gain_db:.1f} dB, WB {s.wb_red:.2f}/{s.wb_blue:.2f}"
        return msg + (f"; {applied.warning('camera')}" if applied.ignored else "")


class SCANT_OT_auto_exposure(_HardwareOperator, bpy.types.Operator):
    """Meter the specimen and set exposure (then gain) so its highlights sit below clipping"""

    bl_idname = "scant.auto_exposure"
    bl_label = "Auto Exposure"

    def run(self, context, s):
        from scant_core.liveview import auto_expose

        dev = session.devices(s)
        r = auto_expose(dev.camera, s.exposure_us, s.gain_db, gamma=dev.config.camera.gamma)
        s.exposure_us, s.gain_db = r.exposure_us, r.gain_db
        state = "converged" if r.converged else "did not converge"
        return f"auto exposure {state}: {r.exposure_us:.0f} µs, {r.gain_db:.1f} dB (level {r.level:.2f})"


class SCANT_OT_live_view(_HardwareOperator, bpy.types.Operator):
    """Start or stop the live view (a preview image refreshed on a timer)"""

    bl_idname = "scant.live_view"
    bl_label = "Live View"

    def run(self, context, s):
        s.live = not s.live
        if s.live:
            refresh_live_view(s)
            scene = context.scene

            def tick():
                st = scene.scant
                if not st.live:
                    return None
                try:
                    refresh_live_view(st)
                except scant_errors() as exc:
                    st.live, st.status = False, str(exc).splitlines()[0]
                    return None
                _redraw()
                return st.live_interval

            session.add_timer(tick, first_interval=s.live_interval)
            return "live view on"
        return "live view off"


class SCANT_OT_snapshot(_HardwareOperator, bpy.types.Operator):
    """Refresh the live image once"""

    bl_idname = "scant.snapshot"
    bl_label = "Snapshot"

    def run(self, context, s):
        info = refresh_live_view(s)
        return f"focus {info['focus']:.1f}, overexposed {100 * info['overexposed']:.2f} %"


class SCANT_OT_move_axis(_HardwareOperator, bpy.types.Operator):
    """Move one axis to its target (one axis at a time, within its limits)"""

    bl_idname = "scant.move_axis"
    bl_label = "Move"

    axis: bpy.props.EnumProperty(items=[("x", "X", ""), ("y", "Y", ""), ("z", "Z", "")])

    def run(self, context, s):
        dev = session.devices(s)
        target = {"x": s.target_x, "y": s.target_y, "z": s.target_z}[self.axis]
        dev.scanner.move(**{self.axis: target})
        _show_positions(s, dev)
        return f"{self.axis.upper()} at {getattr(s, 'pos_' + self.axis):g}"


class SCANT_OT_home(_HardwareOperator, bpy.types.Operator):
    """Home X and Z on their limit switches"""

    bl_idname = "scant.home"
    bl_label = "Home X and Z"

    def run(self, context, s):
        dev = session.devices(s)
        dev.scanner.home(("z", "x"))
        s.homed = True
        _show_positions(s, dev)
        return f"homed: X {s.pos_x:g}°, Z {s.pos_z:g} mm"


class SCANT_OT_zero_y(_HardwareOperator, bpy.types.Operator):
    """Call the current yaw angle zero (Y has no limit switch)"""

    bl_idname = "scant.zero_y"
    bl_label = "Zero Y"

    def run(self, context, s):
        dev = session.devices(s)
        # Y turns without end and has no switch: its zero is wherever it stands when told so.
        dev.scanner.set_y(dev.scanner.axes["y"].cal.home_position)
        _show_positions(s, dev)
        return "Y zeroed"


class SCANT_OT_load_preset(_HardwareOperator, bpy.types.Operator):
    """Load camera, ranges and processing options from a scan.yaml preset"""

    bl_idname = "scant.load_preset"
    bl_label = "Load Preset"

    @classmethod
    def poll(cls, context):
        path = context.scene.scant.preset_path
        if not path or not Path(bpy.path.abspath(path)).is_file():
            return disabled(cls, "choose an existing preset file (a scan.yaml)")
        return poll_no_scan(cls, context)

    def run(self, context, s):
        from scant_core.config import load_config

        path = Path(bpy.path.abspath(s.preset_path))
        session.settings_from_config(s, load_config(path))
        return f"loaded {path}"


class SCANT_OT_save_preset(_HardwareOperator, bpy.types.Operator):
    """Save the panel's settings as a scan.yaml preset"""

    bl_idname = "scant.save_preset"
    bl_label = "Save Preset"

    @classmethod
    def poll(cls, context):
        return bool(context.scene.scant.preset_path) or disabled(cls, "choose a preset file to save to")

    def run(self, context, s):
        from scant_core.config import save_config

        if not s.preset_path:
            raise ValueError("choose a preset file to save to")
        path = save_config(session.config_from_settings(s), Path(bpy.path.abspath(s.preset_path)))
        return f"saved {path}"


class SCANT_OT_start_scan(_HardwareOperator, bpy.types.Operator):
    """Scan every view of the plan into the project folder, off Blender's main thread"""

    bl_idname = "scant.start_scan"
    bl_label = "Start Scan"

    @classmethod
    def poll(cls, context):
        return poll_project(cls, context) and poll_no_scan(cls, context)

    def run(self, context, s):
        sess = session.start_scan(s)
        scene = context.scene

        def tick():
            alive = sess.pump(scene.scant)
            _redraw()
            return 0.25 if alive else None

        session.add_timer(tick, first_interval=0.25)
        return f"scanning {s.views or ''} views into {sess.root}".replace("  ", " ")


class SCANT_OT_abort_scan(_HardwareOperator, bpy.types.Operator):
    """Stop the scan after the current capture; what was captured stays and the scan can resume"""

    bl_idname = "scant.abort_scan"
    bl_label = "Abort Scan"

    @classmethod
    def poll(cls, context):
        return scan_running() or disabled(cls, "no scan is running")

    def run(self, context, s):
        sess = session.current_session()
        if sess is None or not sess.running:
            return "no scan is running"
        sess.abort.set()
        return "aborting after the current capture"


CLASSES = [SCANT_OT_connect, SCANT_OT_disconnect, SCANT_OT_apply_camera, SCANT_OT_auto_exposure, SCANT_OT_live_view,
           SCANT_OT_snapshot, SCANT_OT_move_axis, SCANT_OT_home, SCANT_OT_zero_y, SCANT_OT_load_preset,
           SCANT_OT_save_preset, SCANT_OT_start_scan, SCANT_OT_abort_scan]
