"""Prepare a rigged model for ``synth_render.py``: a normalised .blend and the rig's description.

A project folder (its ground-truth joints rig the reconstructed model, or the ground-truth mesh) or a
.blend with a mesh bound to an armature becomes one armature ``scant_rig`` (every pose bone with its
``scant_limits_deg``) and one mesh ``scant_specimen`` bound to it, with a face attribute ``scant_bone``
and colour-jitter nodes on its materials, and the specimen's landmark empties (``scant_landmark_<i>``,
on their bones) where the add-on placed any; the description lists the bones, keypoints (joints,
then named landmarks), skeleton, body length and one solved cycle of each walking gait. Run through ``synth_render.py prepare JOB.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np

from blender_addon.postprocess.rig import build_armature
from scant_core.project import ProjectPaths
from scant_core.synthdata.randomize import default_limits, solve_gaits
from scant_core.synthdata.rigkeys import rig_keypoints, with_landmarks


class WorkerError(RuntimeError):
    """Bad input: printed as one ``error: ...`` line, exit status 1."""


# ---------------------------------------------------------------------------------------------- prepare

def _mesh_object(name, v, f):
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(v, float).tolist(), [], np.asarray(f, int).tolist())
    me.validate()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _vertices(obj) -> np.ndarray:
    v = np.empty(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", v)
    return v.reshape(-1, 3)


def _cuticle_material():
    """A procedural cuticle for meshes without a texture (the ground-truth mesh)."""
    mat = bpy.data.materials.new("scant_cuticle")
    nt = mat.node_tree
    noise = nt.nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 0.6
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.elements[0].color = (0.04, 0.02, 0.01, 1)
    ramp.color_ramp.elements[1].color = (0.35, 0.18, 0.07, 1)
    nt.links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
    bsdf = nt.nodes["Principled BSDF"]
    nt.links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.35
    return mat


def _add_colour_jitter(mat):
    """Route every Principled BSDF's base colour through hue/saturation/value and contrast nodes
    driven by the object's custom properties (one material, a different look per individual)."""
    nt = mat.node_tree
    if any(n.name == "scant_hsv" for n in nt.nodes):
        return
    for bsdf in [n for n in nt.nodes if n.type == "BSDF_PRINCIPLED"]:
        sock = bsdf.inputs["Base Color"]
        if sock.is_linked:
            src = sock.links[0].from_socket
        else:
            rgb = nt.nodes.new("ShaderNodeRGB")
            rgb.outputs[0].default_value = tuple(sock.default_value)
            src = rgb.outputs[0]
        hsv = nt.nodes.new("ShaderNodeHueSaturation")
        hsv.name = "scant_hsv"
        bc = nt.nodes.new("ShaderNodeBrightContrast")
        for prop, target in (("scant_hue", hsv.inputs["Hue"]), ("scant_saturation", hsv.inputs["Saturation"]),
                             ("scant_value", hsv.inputs["Value"]), ("scant_contrast", bc.inputs["Contrast"])):
            attr = nt.nodes.new("ShaderNodeAttribute")
            attr.attribute_type = "OBJECT"
            attr.attribute_name = prop
            nt.links.new(attr.outputs["Fac"], target)
        nt.links.new(src, hsv.inputs["Color"])
        nt.links.new(hsv.outputs["Color"], bc.inputs["Color"])
        nt.links.new(bc.outputs["Color"], sock)


def _from_project(root: Path, which: str):
    from scant_core.meshio import read_labelled_ply
    from scant_core.postprocess.rig import assign_bones, bone_for_label, labels_from_truth, skeleton_from_joints

    paths = ProjectPaths(root)
    spec = paths.gt_specimen
    if not spec.is_file():
        raise WorkerError(f"{root}: no ground_truth/specimen.json (a project folder needs a rig; save a rigged "
                          "model from Blender as .blend and pass that instead)")
    info = json.loads(spec.read_text())
    joints = info.get("joints")
    if not joints:
        raise WorkerError(f"{spec}: holds no joints (the scene is not an arthropod)")
    bones = skeleton_from_joints(joints)
    gv, gf, gl, names = read_labelled_ply(paths.gt_mesh)
    obj_path = paths.model_file("obj")
    if which == "model" and obj_path.is_file():
        bpy.ops.wm.obj_import(filepath=str(obj_path), forward_axis="Y", up_axis="Z")
        mesh = bpy.context.selected_objects[0]
        v = _vertices(mesh)
        labels = labels_from_truth(v, gv, gf, gl, names)
        # The mounting pin is no part of the animal: drop what lies nearest to it.
        pin = [i for i, lb in enumerate(labels) if bone_for_label(lb) is None]
        if pin:
            import bmesh

            bm = bmesh.new()
            bm.from_mesh(mesh.data)
            bm.verts.ensure_lookup_table()
            bmesh.ops.delete(bm, geom=[bm.verts[i] for i in pin], context="VERTS")
            bm.to_mesh(mesh.data)
            bm.free()
            keep = np.setdiff1d(np.arange(len(labels)), pin)
            labels = [labels[i] for i in keep]
        index = assign_bones(_vertices(mesh), bones, labels)
    else:
        keep_faces = np.array([bone_for_label(names[lb]) is not None for lb in gl])
        f = gf[keep_faces]
        used = np.unique(f)
        remap = np.full(len(gv), -1)
        remap[used] = np.arange(len(used))
        mesh = _mesh_object("scant_specimen", gv[used], remap[f])
        flab = [names[lb] for lb in gl[keep_faces]]
        index = np.full(len(used), -1)
        bi = {b.name: i for i, b in enumerate(bones)}
        for face, lb in zip(remap[f], flab):
            index[face] = bi[bone_for_label(lb)]
        mesh.data.materials.append(_cuticle_material())
        for p in mesh.data.polygons:
            p.use_smooth = True
    arm = build_armature(bones, "scant_rig")
    for i, b in enumerate(bones):
        vg = mesh.vertex_groups.new(name=b.name)
        idx = np.flatnonzero(index == i).tolist()
        if idx:
            vg.add(idx, 1.0, "REPLACE")
    mod = mesh.modifiers.new("rig", "ARMATURE")
    mod.object = arm
    mesh.parent = arm
    return arm, mesh, root.name, float(info.get("length_mm", 0)) or None


def _drop_pin(mesh) -> int:
    """Delete the faces ``scant rig`` labelled pin (its ``scant_part`` attribute): a pin in a training
    image is not the animal. Returns how many went."""
    import bmesh

    parts = list(mesh.get("scant_parts") or [])
    attr = mesh.data.attributes.get("scant_part")
    if "pin" not in parts or attr is None or attr.domain != "FACE":
        return 0
    pin = parts.index("pin")
    values = np.empty(len(mesh.data.polygons), np.int32)
    attr.data.foreach_get("value", values)
    bm = bmesh.new()
    bm.from_mesh(mesh.data)
    bm.faces.ensure_lookup_table()
    doomed = [bm.faces[i] for i in np.flatnonzero(values == pin)]
    bmesh.ops.delete(bm, geom=doomed, context="FACES")
    loose = [v for v in bm.verts if not v.link_faces]
    bmesh.ops.delete(bm, geom=loose, context="VERTS")
    bm.to_mesh(mesh.data)
    bm.free()
    return len(doomed)


def _from_blend(path: Path):
    bpy.ops.wm.open_mainfile(filepath=str(path))
    # The mesh the user chose (the add-on tags it before saving the copy), else the first rigged one.
    tagged = [o for o in bpy.data.objects if o.type == "MESH" and o.get("scant_synth_source")]
    arms = [m.object for o in tagged for m in o.modifiers if m.type == "ARMATURE" and m.object] or \
        [o for o in bpy.data.objects if o.type == "ARMATURE"]
    for arm in arms:
        meshes = [o for o in bpy.data.objects if o.type == "MESH" and any(
            m.type == "ARMATURE" and m.object == arm for m in o.modifiers)]
        if meshes:
            break
    else:
        raise WorkerError(f"{path}: no mesh bound to an armature (rig the specimen in the add-on, then save)")
    mesh = next((o for o in meshes if o.get("scant_synth_source")), meshes[0])
    _drop_pin(mesh)
    landmarks = _landmarks(arm, mesh)
    for o in list(bpy.data.objects):
        if o not in (arm, mesh) and o not in landmarks:
            bpy.data.objects.remove(o)
    if mesh.parent != arm:  # the copies move with their armature: parent it, keeping where it is
        world = mesh.matrix_world.copy()
        mesh.parent = arm
        mesh.matrix_world = world
    return arm, mesh, path.stem, None


def _landmarks(arm, mesh) -> list:
    """The landmarks the add-on's landmark tool placed on this specimen: empties named by their
    ``scant_landmark`` property and parented to a bone of ``arm`` (in their placing order). They stay
    in the prepared file, renamed ``scant_landmark_<i>``: the worker copies them onto every individual,
    so that Blender's own bone parenting carries them into each pose."""
    found = [o for o in bpy.data.objects if o.type == "EMPTY" and "scant_landmark" in o and o.parent == arm
             and o.parent_type == "BONE" and o.parent_bone in arm.data.bones
             and o.get("scant_specimen") in (None, mesh.name)]
    found.sort(key=lambda o: (int(o.get("scant_order", 0)), o.name))
    for i, o in enumerate(found):
        o.name = f"scant_landmark_{i}"
        o.hide_render = True
    return found


def _face_bones(mesh, bone_names: list[str]) -> np.ndarray:
    """The bone each face moves with: the vertex group of its first vertex with the largest weight."""
    groups = {vg.index: vg.name for vg in mesh.vertex_groups}
    index = {n: i for i, n in enumerate(bone_names)}
    vbone = np.full(len(mesh.data.vertices), -1)
    for v in mesh.data.vertices:
        best = max(((g.weight, groups.get(g.group)) for g in v.groups if groups.get(g.group) in index),
                   default=None)
        if best:
            vbone[v.index] = index[best[1]]
    first = np.array([p.vertices[0] for p in mesh.data.polygons])
    return vbone[first]


def prepare(job: dict) -> None:
    src = Path(job["model"])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    rigged = ProjectPaths(src).model_file("blend") if src.is_dir() else None
    if rigged is not None and job.get("mesh", "model") == "model" and rigged.is_file():
        # `scant rig`'s automatic rig of the reconstructed model: what a real scan has.
        arm, mesh, _, length = _from_blend(rigged)
        name = src.name
    elif src.is_dir():
        arm, mesh, name, length = _from_project(src, job.get("mesh", "model"))
    elif src.suffix.lower() == ".blend" and src.is_file():
        arm, mesh, name, length = _from_blend(src)
    else:
        raise WorkerError(f"{src}: not a project folder or a .blend file")
    landmarks = [{"name": str(o["scant_landmark"]), "bone": o.parent_bone, "object": o.name}
                 for o in sorted((o for o in bpy.data.objects if o.name.startswith("scant_landmark_")
                                  and o.parent == arm), key=lambda o: int(o.name.rsplit("_", 1)[1]))]
    arm.name, mesh.name = "scant_rig", "scant_specimen"
    M = arm.matrix_world
    bones = []
    for b in arm.data.bones:  # parents come before children
        pb = arm.pose.bones[b.name]
        if "scant_limits_deg" not in pb:
            pb["scant_limits_deg"] = default_limits(b.name)
        bones.append({"name": b.name, "parent": b.parent.name if b.parent else None,
                      "head": list(M @ b.head_local), "tail": list(M @ b.tail_local),
                      "limits": [float(x) for x in pb["scant_limits_deg"]]})
    fb = _face_bones(mesh, [b["name"] for b in bones])
    attr = mesh.data.attributes.new("scant_bone", "INT", "FACE")
    attr.data.foreach_set("value", fb.astype(np.int32))
    if not mesh.data.materials:
        mesh.data.materials.append(_cuticle_material())
    for mat in mesh.data.materials:
        _add_colour_jitter(mat)
    v = _vertices(mesh)
    Mm = np.array(mesh.matrix_world)
    v = v @ Mm[:3, :3].T + Mm[:3, 3]
    extent = v.max(0) - v.min(0)
    meta = {"name": name, "length_mm": length or float(max(extent[:2])), "bones": bones,
            "rest_centre": [float(x) for x in (v.max(0) + v.min(0)) / 2],
            **with_landmarks(rig_keypoints(bones), landmarks),
            "gaits": solve_gaits(bones)}  # the walks for the gait poses, solved once per model
    bpy.ops.wm.save_as_mainfile(filepath=str(job["blend"]), compress=True)
    Path(job["meta"]).write_text(json.dumps(meta, indent=1))
