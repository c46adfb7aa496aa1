"""Save an automatically rigged specimen as a .blend: ``python rig_blend.py JOB.json``.

Run by ``scant rig`` in a child process so that scant_core never loads bpy. The job names a mesh
(``.npz`` with ``v``, ``f``, ``vertex_bone``, ``face_part``), the bones (name, head, tail, parent;
mm) and the part names, and the ``.blend`` to write. The armature and the rigid binding are the
add-on's own (``blender_addon.postprocess.rig``: ``build_armature``, ``bind_rigid``), so the file
is what *Auto Rig* makes inside Blender. Prints one JSON line: bones and vertices per bone.
"""

import json
import sys
from pathlib import Path

import bpy
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def build(job: dict):
    from blender_addon.postprocess.rig import bind_rigid, build_armature
    from blender_addon.postprocess.scene import use_millimetres
    from scant_core.postprocess.rig import Bone

    use_millimetres(bpy.context.scene)  # 1 unit = 1 mm, as Import Scan sets it
    d = np.load(job["mesh"])
    mesh = bpy.data.meshes.new(job.get("name", "specimen"))
    mesh.from_pydata(d["v"].tolist(), [], d["f"].tolist())
    mesh.update()
    obj = bpy.data.objects.new(job.get("name", "specimen"), mesh)
    bpy.context.scene.collection.objects.link(obj)
    # Each face's part, for selecting a part in Blender (Select by attribute) and for re-scoring.
    attr = mesh.attributes.new("scant_part", "INT", "FACE")
    attr.data.foreach_set("value", d["face_part"].astype(np.int32))
    obj["scant_parts"] = job["parts"]
    bones = [Bone(b["name"], tuple(b["head"]), tuple(b["tail"]), b["parent"]) for b in job["bones"]]
    arm = build_armature(bones)
    counts = bind_rigid(obj, arm, bones, np.asarray(d["vertex_bone"]))
    return obj, arm, counts


def main(path):
    job = json.loads(Path(path).read_text())
    bpy.ops.wm.read_factory_settings(use_empty=True)
    obj, arm, counts = build(job)
    bpy.ops.wm.save_as_mainfile(filepath=str(job["out"]))
    print(json.dumps({"mesh": obj.name, "armature": arm.name, "bones": len(counts), "counts": counts}))


if __name__ == "__main__":
    main(sys.argv[1])
