"""Wing planes without typing: pick the view from a list, click on the wing in the Image Editor (and on
what is not wing), and the cut-out refines the clicks into the wing's pixels (GrabCut inside the
specimen). The plane rides on the nearest body bone when the specimen is rigged.

``scant.mark_wing`` is the interactive one (modal: click, Shift-click, Enter, Esc); it ends by
calling ``scant.wing_from_clicks`` with the points, which scripts and tests call directly.
``scant.wing_from_membrane`` takes masking's proposal instead, where masking found a transparent
membrane in a view (``masks/<view>.membrane.png``): no clicks, or one to pick a wing.
"""

from pathlib import Path

import bpy

from ..postprocess import wing
from ..postprocess.landmarks import armature_of
from ..postprocess.mesh import PostprocessError
from .base import ScantOperator, disabled, poll_project


def _project(context) -> Path:
    s = context.scene.scant
    if not s.project_dir:
        raise PostprocessError("set the scan project folder first (Scanner setup panel)")
    return Path(bpy.path.abspath(s.project_dir))


def _views(self, context):
    """The project's views with a cut-out, for the list (the name says X and Y)."""
    from scant_core.project import ProjectPaths

    s = context.scene.scant
    if not s.project_dir:
        return [("NONE", "(set the project folder)", "")]
    folder = ProjectPaths(Path(bpy.path.abspath(s.project_dir))).cutouts_dir
    views = sorted(p.stem for p in folder.glob("*.png")) if folder.is_dir() else []
    return [(v, v, f"view {v}") for v in views] or [("NONE", "(no cut-outs: process the scan)", "")]


def _membrane_views(self, context):
    """The views masking found a transparent membrane in (``masks/<view>.membrane.png``), for the list."""
    from scant_core.project import ProjectPaths

    s = context.scene.scant
    if not s.project_dir:
        return [("NONE", "(set the project folder)", "")]
    folder = ProjectPaths(Path(bpy.path.abspath(s.project_dir))).masks_dir
    views = sorted(p.name[:-len(".membrane.png")] for p in folder.glob("*.membrane.png")) if folder.is_dir() else []
    return [(v, v, f"view {v}") for v in views] or [("NONE", "(no membrane masks: masking found no transparent wing)", "")]


def _make_plane(self, context, project: Path, mask) -> str:
    """The wing plane from the wing's pixels in ``self.view``, riding on the nearest body bone when the
    selected specimen is rigged; the status line."""
    target = context.active_object if context.active_object and context.active_object.type == "MESH" else None
    res = wing.create_wing_plane(project, self.view, wing_mask=mask, mesh_obj=target,
                                 remove_vertices=self.remove_vertices,
                                 orient=self.orient if target is not None else "view")
    arm = armature_of(target)
    bone = wing.parent_to_nearest_bone(res.obj, arm) if arm is not None else None
    return (f"{res.obj.name}: {int(mask.sum())} wing pixels at {res.depth_mm:.1f} mm"
            + (f", riding on bone {bone}" if bone else ""))


def _points(text: str) -> list[tuple[float, float]]:
    """"x,y x,y ..." -> [(x, y), ...]"""
    out = []
    for pair in text.replace(";", " ").split():
        try:
            x, y = (float(v) for v in pair.split(","))
        except ValueError:
            raise PostprocessError(f"point {pair!r}: write x,y in pixels, points apart by spaces") from None
        out.append((x, y))
    return out


# The plane's options, shared by the click and membrane operators (module constants: see properties.py).
_ORIENT = bpy.props.EnumProperty(name="Orientation", items=[
    ("fit", "Fit to the wing", "the plane of the reconstructed membrane: right from every view"),
    ("view", "Face the view", "perpendicular to the source view: needs no reconstructed wing")], default="fit")
_REMOVE_FRAGMENTS = bpy.props.BoolProperty(name="Remove wing fragments", default=False)


class SCANT_OT_wing_from_clicks(ScantOperator, bpy.types.Operator):
    """Make a wing plane from points on the wing (and on what is not wing) in a view, refined by its cut-out"""

    bl_idname = "scant.wing_from_clicks"
    bl_label = "Wing Plane from Clicks"

    view: bpy.props.EnumProperty(name="View", items=_views, description="the view the wing is seen best in")
    wing_points: bpy.props.StringProperty(name="On the wing", description="pixels x,y apart by spaces")
    body_points: bpy.props.StringProperty(name="Not wing", description="pixels x,y apart by spaces (optional)")
    orient: _ORIENT
    remove_vertices: _REMOVE_FRAGMENTS

    @classmethod
    def poll(cls, context):
        return poll_project(cls, context) and (context.mode == "OBJECT" or disabled(cls, "switch to Object Mode"))

    def run(self, context, s):
        if self.view in ("", "NONE"):
            raise PostprocessError("choose the view the wing is seen best in (process the scan first)")
        project = _project(context)
        mask = wing.wing_from_clicks(project, self.view, _points(self.wing_points), _points(self.body_points))
        return _make_plane(self, context, project, mask)


class SCANT_OT_wing_from_membrane(ScantOperator, bpy.types.Operator):
    """Make a wing plane from masking's membrane mask of a view (its largest region, or the one nearest a point)"""

    bl_idname = "scant.wing_from_membrane"
    bl_label = "Wing from Membrane Mask"

    view: bpy.props.EnumProperty(name="View", items=_membrane_views,
                                 description="a view masking found a transparent membrane in")
    near: bpy.props.StringProperty(name="Near", description="optional pixel x,y: the membrane region nearest it "
                                   "(a view showing both wings); empty: the largest")
    orient: _ORIENT
    remove_vertices: _REMOVE_FRAGMENTS

    @classmethod
    def poll(cls, context):
        if not (poll_project(cls, context) and (context.mode == "OBJECT" or disabled(cls, "switch to Object Mode"))):
            return False
        return _membrane_views(cls, context)[0][0] != "NONE" or disabled(
            cls, "masking found no transparent membrane in any view (no masks/<view>.membrane.png): mark the wing "
            "by clicks instead")

    def run(self, context, s):
        if self.view in ("", "NONE"):
            raise PostprocessError("no view with a membrane mask: masking found no transparent wing (mark it by "
                                   "clicks instead)")
        project = _project(context)
        near = _points(self.near)
        mask = wing.wing_from_membrane(project, self.view, near[0] if near else None)
        return _make_plane(self, context, project, mask)


class SCANT_OT_mark_wing(bpy.types.Operator):
    """Click on the wing in the Image Editor (Shift-click: not wing); Enter makes the plane, Esc cancels"""

    bl_idname = "scant.mark_wing"
    bl_label = "Mark Wing…"

    view: bpy.props.EnumProperty(name="View", items=_views)

    @classmethod
    def poll(cls, context):
        return poll_project(cls, context) and (context.mode == "OBJECT" or disabled(cls, "switch to Object Mode"))

    def invoke(self, context, event):
        from scant_core.project import ProjectPaths

        if self.view in ("", "NONE"):
            self.report({"ERROR"}, "choose the view the wing is seen best in (process the scan first)")
            return {"CANCELLED"}
        path = ProjectPaths(_project(context)).cutout_png(self.view)
        self._image = bpy.data.images.load(str(path), check_existing=True)
        editors = [a for a in context.screen.areas if a.type == "IMAGE_EDITOR"] if context.screen else []
        if not editors:
            self.report({"ERROR"}, "open an Image Editor to click in (any area: Editor Type > Image Editor)")
            return {"CANCELLED"}
        editors[0].spaces.active.image = self._image
        self._wing, self._body = [], []
        context.window_manager.modal_handler_add(self)
        self._status(context)
        return {"RUNNING_MODAL"}

    def _status(self, context):
        context.workspace.status_text_set(f"Mark wing in {self.view}: click on the wing ({len(self._wing)}), "
                                          f"Shift-click not wing ({len(self._body)}); Enter: make the plane, Esc: cancel")

    def _pixel(self, context, event):
        for area in context.screen.areas:
            if area.type != "IMAGE_EDITOR":
                continue
            for region in area.regions:
                if region.type == "WINDOW" and region.x <= event.mouse_x < region.x + region.width \
                        and region.y <= event.mouse_y < region.y + region.height:
                    u, v = region.view2d.region_to_view(event.mouse_x - region.x, event.mouse_y - region.y)
                    w, h = self._image.size
                    if 0 <= u < 1 and 0 <= v < 1:
                        return u * w, (1.0 - v) * h  # image row 0 is the top; the editor's v = 0 the bottom
        return None

    def modal(self, context, event):
        if event.type == "ESC":
            context.workspace.status_text_set(None)
            return {"CANCELLED"}
        if event.type in {"RET", "NUMPAD_ENTER"} and event.value == "PRESS":
            context.workspace.status_text_set(None)
            if not self._wing:
                self.report({"ERROR"}, "no click on the wing yet")
                return {"CANCELLED"}
            fmt = lambda pts: " ".join(f"{x:.1f},{y:.1f}" for x, y in pts)  # noqa: E731
            return bpy.ops.scant.wing_from_clicks(view=self.view, wing_points=fmt(self._wing),
                                                  body_points=fmt(self._body))
        if event.type == "LEFTMOUSE" and event.value == "PRESS":
            p = self._pixel(context, event)
            if p is None:
                return {"PASS_THROUGH"}
            (self._body if event.shift else self._wing).append(p)
            self._status(context)
            return {"RUNNING_MODAL"}
        return {"PASS_THROUGH"}


CLASSES = [SCANT_OT_wing_from_clicks, SCANT_OT_mark_wing, SCANT_OT_wing_from_membrane]
