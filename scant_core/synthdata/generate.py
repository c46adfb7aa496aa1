"""``scant synth-data``: render labelled samples of rigged specimens on a Dask cluster, then write the formats.

Each model is first *prepared* (the add-on's helper ``synth_render.py prepare``: a normalised
.blend with the rig, joint limits and bone-per-face table, plus its description), once per content
hash of its files. Samples are then rendered in chunks of ``per_task`` by one Blender process each
(a task on the cluster; Blender's start and EEVEE's shader compilation are paid once per chunk).
Every sample's JSON record is its done record: it is written last and carries the digest of
everything the sample depends on (the model's files, its seed, size, engine, options and the
worker's code), so a rerun, or a run killed midway and started again, renders only what is missing
or changed. The formats and the contact sheet are then written from all records.

Layout of ``out``::

    models/<model>-<digest>.blend|.json    prepared rigs
    samples/<name>.jpg, <name>_ids.png, <name>.json   the renders, instance IDs and labels
    samples/<name>_depth.exr, <name>_normal.exr       with ``passes``
    coco/  yolo/  dlc/<task>-<scorer>/      the formats (scant_core.synthdata writers)
    report/contact_sheet.jpg  report/summary.json
    log.jsonl                               one line per sample rendered or skipped, per run
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .labels import Camera, Instance, LabelError, Sample
from .randomize import POSE_MODES, inputs_digest, sample_seed
from .rigkeys import category_for

REPO = Path(__file__).resolve().parents[2]
WORKER = REPO / "blender_addon" / "helpers" / "synth_render.py"
FORMATS = ("coco", "yolo", "dlc")
ENGINES = ("eevee", "cycles")
REPORT = "report"  # the output's own report folder (the output is not a scan project)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".hdr", ".exr", ".tif", ".tiff")


class SynthError(ValueError):
    """Bad input to synth-data (one line naming the file and what to do)."""


@dataclass
class SynthOptions:
    n: int = 100
    out: Path = Path("synthetic")
    formats: tuple[str, ...] = FORMATS
    width: int = 1024
    height: int = 1024
    seed: int = 0
    engine: str = "cycles"
    samples: int | None = None  # render samples per pixel (Cycles) / temporal samples (EEVEE); None: the engine's
    backgrounds: Path | None = None
    workers: int = 1
    scheduler: str | None = None
    per_task: int = 8  # samples per Blender process
    threads: int = 0  # render threads per process (0: all cores)
    image_format: str = "jpg"
    jpeg_quality: int = 90
    max_individuals: int = 3
    pose_mode: str = "mixed"
    camera_shake: float = 0.2  # probability of camera shake (motion blur) in a sample
    animal_motion: float = 0.15  # probability that an individual moves while the shutter is open
    mesh: str = "model"  # project folders: the reconstructed model, or "truth"
    val_every: int = 10  # every val_every-th sample goes to the val split (0: none)
    sheet: int = 16  # samples on the contact sheet
    overrides: dict = field(default_factory=dict)  # sample name -> scene override (constructed tests)
    keep_blend: tuple[str, ...] = ()  # sample names whose posed scene is saved (tests)
    passes: tuple[str, ...] = ()  # extra exact passes: depth (camera z, mm), normal (world), as EXR

    def check(self) -> None:
        if self.n < 1:
            raise SynthError(f"--n {self.n}: at least one sample")
        bad = [f for f in self.formats if f not in FORMATS]
        if bad:
            raise SynthError(f"--formats: {', '.join(bad)} unknown; choose from {', '.join(FORMATS)}")
        if self.engine not in ENGINES:
            raise SynthError(f"--engine {self.engine}: choose eevee or cycles")
        if self.samples is not None and self.samples < 0:
            raise SynthError(f"--samples {self.samples}: at least 1 (or 0 for the engine's default)")
        if self.width < 16 or self.height < 16:
            raise SynthError(f"--size {self.width}x{self.height}: at least 16x16")
        if self.pose_mode not in POSE_MODES:
            raise SynthError(f"--pose {self.pose_mode}: choose from {', '.join(POSE_MODES)}")
        for flag, p in (("--camera-shake", self.camera_shake), ("--animal-motion", self.animal_motion)):
            if not 0.0 <= p <= 1.0:
                raise SynthError(f"{flag} {p}: a probability, between 0 and 1")
        bad = [p for p in self.passes if p not in ("depth", "normal")]
        if bad:
            raise SynthError(f"--passes: {', '.join(bad)} unknown; choose from depth, normal")
        if self.image_format not in ("jpg", "png"):
            raise SynthError(f"--image-format {self.image_format}: choose jpg or png")
        if self.backgrounds is not None and not Path(self.backgrounds).is_dir():
            raise SynthError(f"--backgrounds {self.backgrounds}: not a folder (give a folder of images or HDRIs)")


@dataclass
class SynthResult:
    out: Path
    rendered: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    dropped_instances: int = 0
    formats: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    render_seconds: float = 0.0
    bytes_per_sample: float = 0.0
    workers: int = 0

    def summary(self) -> dict:
        d = asdict(self)
        d["out"] = str(self.out)
        d["rendered"], d["skipped"] = len(self.rendered), len(self.skipped)
        return d


# Render samples when none are asked for: Cycles' noise needs a few; EEVEE's one temporal sample is a
# whole frame on software GL (~8 CPU s at 1024 x 1024) and looks like more (benchmarks/synth_data.py).
DEFAULT_SAMPLES = {"cycles": 8, "eevee": 1}


def render_samples(engine: str, samples: int | None) -> int:
    """The render samples a run uses: ``samples``, or the engine's default where it is None or 0."""
    return int(samples) if samples else DEFAULT_SAMPLES[engine]


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise SynthError(f"--size {text!r}: write it as WIDTHxHEIGHT, e.g. 1024x1024") from None
    return w, h


def _file_digest(h, path: Path) -> None:
    h.update(str(path.name).encode())
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)


def _code_digest() -> str:
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    kin = here.parent / "kinematics"  # the gait poses are solved by its walk
    for p in (WORKER, WORKER.parent / "synth_prepare.py", WORKER.parent / "synth_scene.py", here / "randomize.py",
              here / "rigkeys.py",
              kin / "gait.py", kin / "ik.py", kin / "skeleton.py"):
        _file_digest(h, p)
    return h.hexdigest()[:16]


def model_files(model: Path, mesh: str) -> list[Path]:
    """The files a model's rig is made from (what its digest covers); a one-line error if it is not a model."""
    model = Path(model)
    if model.is_file() and model.suffix.lower() == ".blend":
        return [model]
    if model.is_dir():
        from ..project import ProjectPaths

        paths = ProjectPaths(model)
        rigged = paths.model_file("blend")  # `scant rig`'s automatic rig of the reconstructed model: first choice
        if mesh == "model" and rigged.is_file():
            return [rigged]
        spec = paths.gt_specimen  # a synthetic project's true joints: the rig (issue 21's accepted input)
        if not spec.is_file():
            raise SynthError(f"{model}: no rig (no model/specimen.blend and no ground_truth/specimen.json); run "
                             f"`scant rig {model}`, or rig the model in Blender and pass the saved .blend")
        files = [spec, paths.gt_mesh]
        if mesh == "model" and paths.model_file("obj").is_file():
            files += [p for p in (paths.model_file(x) for x in ("obj", "mtl", "png")) if p.is_file()]
        missing = [p for p in files if not p.is_file()]
        if missing:
            raise SynthError(f"{missing[0]}: missing (the project's ground truth is incomplete)")
        return files
    raise SynthError(f"{model}: not a project folder or a .blend file")


def _run_worker(mode: str, job: dict, job_path: Path, timeout: float | None = None) -> subprocess.CompletedProcess:
    job_path.parent.mkdir(parents=True, exist_ok=True)
    job_path.write_text(json.dumps(job, indent=1))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, str(WORKER), mode, str(job_path)], capture_output=True, text=True,
                          env=env, timeout=timeout)


def prepare_task(model: str, mesh: str, blend: str, meta: str) -> dict:
    """Prepare one model (skipped when its .blend and description exist: the digest is in the name)."""
    if Path(blend).is_file() and Path(meta).is_file():
        return {"status": "skipped", "meta": meta}
    run = _run_worker("prepare", {"model": model, "mesh": mesh, "blend": blend, "meta": meta},
                      Path(meta).parent.parent / "jobs" / f"prepare-{Path(meta).name}")
    if run.returncode != 0:
        lines = [ln for ln in (run.stderr or run.stdout).splitlines() if ln.strip()]
        err = next((ln[7:] for ln in lines if ln.startswith("error: ")), lines[-1] if lines else "failed")
        return {"status": "failed", "error": f"{model}: {err}"}
    return {"status": "done", "meta": meta}


def render_task(job: dict, job_path: str, prepared: dict | None = None) -> dict:
    """Render one chunk of samples in one Blender process; returns the names done and any error."""
    if prepared is not None and prepared.get("status") == "failed":
        return {"done": [], "error": prepared["error"]}
    t0 = time.perf_counter()
    run = _run_worker("render", job, Path(job_path))
    done = []
    for line in run.stdout.splitlines():
        if line.startswith("{"):
            try:
                done.append(json.loads(line)["name"])
            except (ValueError, KeyError):
                pass
    error = None
    if run.returncode != 0:
        lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
        error = next((ln[7:] for ln in lines if ln.startswith("error: ")), "\n".join(lines[-5:]) or "failed")
    return {"done": done, "error": error, "seconds": time.perf_counter() - t0}


def _is_done(samples_dir: Path, name: str, digest: str) -> bool:
    rec = samples_dir / f"{name}.json"
    if not rec.is_file():
        return False
    try:
        r = json.loads(rec.read_text())
    except ValueError:
        return False
    files = [r["image"], r["ids"], *r.get("passes", {}).values()]
    return r.get("digest") == digest and all((samples_dir / f).is_file() for f in files)


def _log(out: Path, event: dict) -> None:
    with open(out / "log.jsonl", "a") as f:
        f.write(json.dumps({"time": round(time.time(), 3), **event}) + "\n")


def _client(o: SynthOptions):
    from distributed import Client, LocalCluster

    if o.scheduler:
        return Client(o.scheduler, timeout="20s"), None
    # Processes, one thread each: every task is a Blender subprocess that uses the cores itself.
    cluster = LocalCluster(n_workers=o.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None)
    return Client(cluster), cluster


def load_sample(samples_dir: Path, record: dict, category, split: str = "train") -> tuple[Sample, int]:
    """A ``Sample`` from a done record and its ID image; returns it and the instances dropped (no pixel)."""
    import cv2

    ids = cv2.imread(str(samples_dir / record["ids"]), cv2.IMREAD_UNCHANGED)
    if ids is None:
        raise LabelError(f"{samples_dir / record['ids']}: cannot read the instance-ID image (rerun to re-render)")
    cam = Camera(np.array(record["camera"]["K"]), np.array(record["camera"]["R"]), np.array(record["camera"]["t"]))
    instances, dropped = [], 0
    for inst in record["instances"]:
        mask = ids == inst["id"]
        if not mask.any():
            dropped += 1  # hidden behind the others or outside the frame
            continue
        instances.append(Instance(category, mask, np.array(inst["keypoints"]), np.array(inst["visibility"]),
                                  np.array(inst["keypoints_3d"])))
    return Sample(record["name"], samples_dir / record["image"], record["width"], record["height"], cam,
                  instances, split), dropped


def contact_sheet(samples: list[Sample], path: Path, columns: int = 4, thumb: int = 256) -> Path:
    """A JPEG grid of the samples with each instance's box, skeleton and keypoints drawn
    (filled: seen, ring: hidden)."""
    import cv2

    colours = [(0, 200, 255), (255, 120, 0), (80, 255, 80), (255, 0, 200), (0, 80, 255), (255, 255, 0)]
    tiles = []
    for s in samples:
        img = cv2.imread(str(s.image), cv2.IMREAD_COLOR)
        f = thumb / max(s.width, s.height)
        img = cv2.resize(img, (round(s.width * f), round(s.height * f)), interpolation=cv2.INTER_AREA)
        for i, inst in enumerate(s.instances):
            c = colours[i % len(colours)]
            x, y, w, h = inst.bbox
            cv2.rectangle(img, (int(x * f), int(y * f)), (int((x + w) * f), int((y + h) * f)), c, 1)
            names = {k: j for j, k in enumerate(inst.category.keypoints)}
            for a, b in inst.category.skeleton:
                ia, ib = names[a], names[b]
                if inst.visibility[ia] and inst.visibility[ib]:
                    pa, pb = inst.keypoints[ia] * f, inst.keypoints[ib] * f
                    cv2.line(img, (int(pa[0]), int(pa[1])), (int(pb[0]), int(pb[1])), c, 1, cv2.LINE_AA)
            for (kx, ky), v in zip(inst.keypoints * f, inst.visibility):
                if v:
                    cv2.circle(img, (int(kx), int(ky)), 2, c, -1 if v == 2 else 1, cv2.LINE_AA)
        tile = np.zeros((thumb, thumb, 3), np.uint8)
        tile[:img.shape[0], :img.shape[1]] = img
        cv2.putText(tile, s.name, (4, img.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + columns]) for i in range(0, len(tiles), columns)]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.vstack(rows), [cv2.IMWRITE_JPEG_QUALITY, 88])
    return path


def generate(models: list[Path], options: SynthOptions, progress=None) -> SynthResult:
    """Render ``options.n`` samples from ``models`` (sample i from model i mod len(models)) and write the formats."""
    from distributed import as_completed

    o = options
    o.check()
    if not models:
        raise SynthError("name at least one rigged model (a project folder or a .blend)")
    t0 = time.perf_counter()
    files = {Path(m).resolve(): model_files(Path(m), o.mesh) for m in models}  # every model checked first
    out = Path(o.out).resolve()
    samples_dir, models_dir = out / "samples", out / "models"
    for d in (samples_dir, models_dir):
        d.mkdir(parents=True, exist_ok=True)
    backgrounds = sorted(str(p.resolve()) for p in Path(o.backgrounds).iterdir()
                         if p.suffix.lower() in IMAGE_SUFFIXES) if o.backgrounds else []
    if o.backgrounds and not backgrounds:
        raise SynthError(f"--backgrounds {o.backgrounds}: holds no images (.png, .jpg, .tif) or HDRIs (.hdr, .exr)")
    code = _code_digest()
    plan = []
    for m in models:
        m = Path(m).resolve()
        h = hashlib.sha256(code.encode() + o.mesh.encode())
        for f in files[m]:
            _file_digest(h, f)
        digest = h.hexdigest()[:16]
        stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in m.stem if m.is_file()) if m.is_file() \
            else "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in m.name)
        plan.append({"model": str(m), "digest": digest, "blend": str(models_dir / f"{stem}-{digest}.blend"),
                     "meta": str(models_dir / f"{stem}-{digest}.json")})
    render_opts = {"width": o.width, "height": o.height, "engine": o.engine,
                   "samples": render_samples(o.engine, o.samples),
                   "image_format": o.image_format, "jpeg_quality": o.jpeg_quality, "passes": list(o.passes),
                   "options": {"max_individuals": o.max_individuals, "pose_mode": o.pose_mode,
                               "backgrounds": backgrounds, "motion_blur": o.camera_shake,
                               "animal_motion": o.animal_motion}}
    bg_stamp = [(b, os.path.getsize(b)) for b in backgrounds]
    names = [f"s{i:06d}" for i in range(o.n)]
    items: dict[int, list[dict]] = {}
    result = SynthResult(out=out)
    run_id = uuid.uuid4().hex[:8]
    for i, name in enumerate(names):
        mi = i % len(plan)
        seed = sample_seed(o.seed, i)
        override = o.overrides.get(name)
        digest = inputs_digest(plan[mi]["digest"], seed, render_opts, bg_stamp, override)
        if _is_done(samples_dir, name, digest):
            result.skipped.append(name)
            _log(out, {"run": run_id, "sample": name, "status": "skipped", "digest": digest})
            continue
        item = {"name": name, "seed": seed, "digest": digest}
        if override:
            item["override"] = override
        if name in o.keep_blend:
            item["keep_blend"] = True
        items.setdefault(mi, []).append(item)
    if items:
        client, cluster = _client(o)
        result.workers = len(client.scheduler_info().get("workers", {}))
        try:
            prepared = {mi: client.submit(prepare_task, plan[mi]["model"], o.mesh, plan[mi]["blend"],
                                          plan[mi]["meta"], key=f"prepare-{run_id}-{mi}", pure=False)
                        for mi in items}
            futures = []
            for mi, todo in items.items():
                for c in range(0, len(todo), o.per_task):
                    chunk = todo[c:c + o.per_task]
                    job = {**render_opts, "blend": plan[mi]["blend"], "meta": plan[mi]["meta"],
                           "threads": o.threads, "out": str(samples_dir), "items": chunk}
                    futures.append(client.submit(render_task, job, str(out / "jobs" / f"{run_id}-{mi}-{c}.json"),
                                                 prepared[mi], key=f"render-{run_id}-{mi}-{c}", pure=False))
            total, finished = sum(len(t) for t in items.values()), 0
            for fut in as_completed(futures):
                r = fut.result()
                result.render_seconds += r.get("seconds", 0.0)
                for name in r["done"]:
                    result.rendered.append(name)
                    _log(out, {"run": run_id, "sample": name, "status": "rendered"})
                finished += len(r["done"])
                if r["error"]:
                    result.failed[f"task {len(result.failed)}"] = r["error"]
                    _log(out, {"run": run_id, "status": "failed", "error": r["error"]})
                if progress:
                    progress(finished, total, f"{finished}/{total} rendered")
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    metas = [json.loads(Path(p["meta"]).read_text()) if Path(p["meta"]).is_file() else None for p in plan]
    cats = [category_for(m["name"], m) if m else None for m in metas]
    samples = []
    for i, name in enumerate(names):
        rec_path = samples_dir / f"{name}.json"
        if not rec_path.is_file() or cats[i % len(plan)] is None:
            continue
        rec = json.loads(rec_path.read_text())
        split = "val" if o.val_every and i % o.val_every == o.val_every - 1 else "train"
        s, dropped = load_sample(samples_dir, rec, cats[i % len(plan)], split)
        result.dropped_instances += dropped
        samples.append(s)
    if samples:
        from . import write_coco, write_dlc, write_yolo

        if "coco" in o.formats:
            result.formats["coco"] = str(out / "coco")
            write_coco(samples, out / "coco")
        if "yolo" in o.formats:
            result.formats["yolo"] = str(out / "yolo")
            write_yolo(samples, out / "yolo")
        if "dlc" in o.formats:
            result.formats["dlc"] = str(write_dlc(samples, out / "dlc" / "synthetic-scant"))
        contact_sheet(samples[:o.sheet], out / REPORT / "contact_sheet.jpg")
        per = [sum((samples_dir / f).stat().st_size for f in (f"{s.name}.json", s.image.name, f"{s.name}_ids.png"))
               for s in samples]
        result.bytes_per_sample = float(np.mean(per))
    result.seconds = time.perf_counter() - t0
    (out / REPORT).mkdir(exist_ok=True)
    (out / REPORT / "summary.json").write_text(json.dumps(result.summary(), indent=1))
    return result
