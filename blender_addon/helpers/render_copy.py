"""Render a saved copy of a scene in a child Blender: ``python render_copy.py JOB.json`` (or
``blender -b --python render_copy.py -- JOB.json``), started by the add-on's modal render operators.

The job names the copy (``blend``), what to render (``kind``: ``still`` through a camera with the
scanner lighting's settings, or ``turntable``: the scene's frame range to an MP4 and/or a GIF) and
where to write the list of files made (``result``). Progress goes to stdout as
``scant-progress DONE TOTAL`` lines (samples of a still, frames of a turntable), which the parent
reads into its progress bar. Bad input exits with status 2 and one ``error:`` line.
"""

import importlib
import json
import re
import sys
from pathlib import Path

import bpy

PACKAGE = Path(__file__).resolve().parents[1]  # the add-on, whatever its folder is called
sys.path.insert(0, str(PACKAGE.parent))


def _module(name: str):
    return importlib.import_module(f"{PACKAGE.name}.postprocess.{name}")


def _progress(done: int, total: int) -> None:
    print(f"scant-progress {done} {total}", flush=True)


def main(job_path: str) -> int:
    job = json.loads(Path(job_path).read_text())
    sys.path += [p for p in job.get("sys_path", []) if p not in sys.path]  # the parent's: scant_core, wheels
    if Path(bpy.data.filepath or "-").resolve() != Path(job["blend"]).resolve():
        bpy.ops.wm.open_mainfile(filepath=job["blend"], load_ui=False)
    lighting, scene_mod = _module("lighting"), _module("scene")
    mesh = _module("mesh")
    scene = bpy.context.scene
    try:
        if job["kind"] == "still":
            samples = re.compile(r"Sample (\d+)/(\d+)")

            def stats(text, *_):
                m = samples.search(text if isinstance(text, str) else "")
                if m:
                    _progress(int(m.group(1)), int(m.group(2)))

            bpy.app.handlers.render_stats.append(stats)
            cam = bpy.data.objects.get(job["camera"])
            outputs = [lighting.render_inspection(cam, Path(job["path"]), samples=job["samples"],
                                                  resolution_percentage=job.get("percentage", 100))]
        elif job["kind"] == "turntable":
            frames = scene.frame_end - scene.frame_start + 1
            done = [0]

            def frame_done(sc, *_):
                if sc.name == scene.name:  # not the encoder's own scene
                    done[0] += 1
                    _progress(min(done[0], frames), frames + 1)  # the encoding is the last step

            bpy.app.handlers.render_post.append(frame_done)
            outputs = scene_mod.render_turntable(Path(job["mp4"]) if job.get("mp4") else None,
                                                 Path(job["gif"]) if job.get("gif") else None,
                                                 job["width"], job["height"], job.get("engine", "cycles"),
                                                 job["samples"])
        else:
            raise mesh.PostprocessError(f"{job_path}: unknown render kind {job['kind']!r} (still, turntable)")
    except mesh.PostprocessError as exc:
        print(f"error: {exc}", flush=True)
        return 2
    Path(job["result"]).write_text(json.dumps({"outputs": [str(p) for p in outputs]}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[-1]))
