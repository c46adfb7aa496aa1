"""Collections at scale: every stage of many projects as tasks on a Dask cluster.

Stacking, masking and camera metadata are one task per view, poses and
reconstruction one per project; a view's mask waits for its stack, its
metadata for its mask, a project's poses for all its views. Tasks take and
return paths and small records, never images: the projects live on storage
every worker sees, as they would on a cluster.

Resuming is by content: when a task finishes it writes
``batch/done/<task>.json`` (atomically) holding a hash of everything it read
(the raw files' bytes, the EDOF image's pixels, the masks, the config section
that steers it; for the metadata task, which tags files in place, the files
as it left them). A rerun skips a task whose record matches its inputs today
and whose outputs exist, so a second run does no work, a run killed midway
picks up where it stopped, and a changed option or a retaken capture redoes
exactly what depends on it. ``batch/log.jsonl`` lists every start and finish, for
the record (and for the test that no view is done twice).

A failing task is reported with its error and does not stop the others; what
depends on it is skipped and says why.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

STAGES = ("stack", "mask", "metadata", "poses", "reconstruct")


@dataclass
class BatchOptions:
    scheduler: str | None = None  # tcp://host:port of a running cluster; None: a LocalCluster here
    workers: int = 2
    threads_per_worker: int = 1
    stages: tuple[str, ...] = STAGES
    force: bool = False


@dataclass
class TaskOutcome:
    task: str
    project: str
    status: str  # done, skipped, failed, blocked
    seconds: float = 0.0
    error: str | None = None


@dataclass
class BatchResult:
    outcomes: list[TaskOutcome] = field(default_factory=list)
    seconds: float = 0.0
    workers: int = 0

    def count(self, status: str) -> int:
        return sum(1 for o in self.outcomes if o.status == status)

    def summary(self) -> dict:
        return {"done": self.count("done"), "skipped": self.count("skipped"), "failed": self.count("failed"),
                "blocked": self.count("blocked"), "seconds": round(self.seconds, 2), "workers": self.workers,
                "failures": [{"project": o.project, "task": o.task, "error": o.error}
                             for o in self.outcomes if o.status in ("failed", "blocked")]}


# ------------------------------------------------------------------ hashing and records


def _hash_files(h, files) -> None:
    for f in files:
        f = Path(f)
        h.update(str(f.name).encode())
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)


def _hash_pixels(h, images) -> None:
    """Decoded images, not their files: the EDOF's bytes change when the metadata stage writes its
    EXIF (after masking), its pixels only when it is stacked anew."""
    from .project import read_image

    for f in images:
        img = read_image(Path(f), bgr=True)
        h.update(f"{Path(f).name} {img.dtype} {img.shape}".encode())
        h.update(img.tobytes())


def _digest(files, *parts, images=()) -> str:
    h = hashlib.sha256()
    _hash_files(h, sorted(files))
    _hash_pixels(h, sorted(images))
    for p in parts:
        h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _task_file(root: Path, task: str) -> Path:
    from .project import ProjectPaths

    return ProjectPaths(Path(root)).batch_done_dir / f"{task.replace(':', '__')}.json"


def _log(root: Path, event: dict) -> None:
    from .project import ProjectPaths

    path = ProjectPaths(Path(root)).batch_log
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps({**event, "time": time.time(), "pid": os.getpid()}) + "\n"
    # One short write in append mode is atomic enough for a log several processes share.
    with open(path, "a") as fh:
        fh.write(line)
        fh.flush()
        os.fsync(fh.fileno())


def _done(root: Path, task: str, inputs: str, outputs: list[Path]) -> bool:
    rec_path = _task_file(root, task)
    try:
        rec = json.loads(rec_path.read_text())
    except (OSError, ValueError):
        return False
    return rec.get("inputs") == inputs and all((Path(root) / o).exists() for o in rec.get("outputs", []))


def _record(root: Path, task: str, inputs: str, outputs: list[str], seconds: float) -> None:
    path = _task_file(root, task)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps({"task": task, "inputs": inputs, "outputs": outputs, "seconds": seconds}))
    os.replace(tmp, path)


# ------------------------------------------------------------------ the tasks (run on workers)


def _view_records(root: Path, view: str) -> list[dict]:
    from .project import Manifest, ProjectPaths

    return [r for r in Manifest(ProjectPaths(root).manifest).read() if r["view"] == view]


def _run(root: str, task: str, inputs_fn, work_fn, outputs_fn, force: bool, run_id: str,
         in_place: bool = False) -> dict:
    """The shape of every task: hash the inputs, skip if recorded, else do the work and record it.

    ``in_place``: the task rewrites what it hashes (the metadata task tags its images), so the record
    keeps the hash of them as the task left them; anything that rewrites them later redoes it.
    """
    root = Path(root)
    t0 = time.perf_counter()
    try:
        inputs = inputs_fn()
        if not force and _done(root, task, inputs, []):
            return {"task": task, "status": "skipped", "seconds": 0.0}
        _log(root, {"event": "start", "task": task, "run": run_id})
        work_fn()
        outputs = [str(p) for p in outputs_fn()]
        missing = [o for o in outputs if not (root / o).exists()]
        if missing:
            raise RuntimeError(f"{task}: finished without writing {missing[0]}")
        if in_place:
            inputs = inputs_fn()
        dt = time.perf_counter() - t0
        _record(root, task, inputs, outputs, dt)
        _log(root, {"event": "finish", "task": task, "run": run_id, "seconds": dt})
        return {"task": task, "status": "done", "seconds": dt}
    except Exception as exc:  # noqa: BLE001 - reported per task; the batch goes on
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        _log(root, {"event": "fail", "task": task, "run": run_id, "error": msg})
        return {"task": task, "status": "failed", "seconds": time.perf_counter() - t0, "error": msg}


def _blocked(task: str, deps: list[dict]) -> dict | None:
    bad = [d for d in deps if d["status"] in ("failed", "blocked")]
    if bad:
        return {"task": task, "status": "blocked", "seconds": 0.0,
                "error": f"needs {bad[0]['task']}, which {bad[0]['status']}: {bad[0].get('error')}"}
    return None


def stack_task(root: str, view: str, force: bool = False, run_id: str = "") -> dict:
    from .config import load_config
    from .pipeline import stack_view
    from .project import ProjectPaths

    paths = ProjectPaths(Path(root))
    cfg = load_config(paths.config)
    if not cfg.stacking.enabled:
        return {"task": f"stack:{view}", "status": "skipped", "seconds": 0.0}  # as `scant process` does
    recs = _view_records(paths.root, view)

    def inputs():
        if len(recs) < len(cfg.slices()):
            raise RuntimeError(f"{view}: only {len(recs)} of {len(cfg.slices())} slices captured; finish the scan")
        return _digest([paths.root / r["file"] for r in recs], cfg.stacking.model_dump(mode="json"))

    return _run(root, f"stack:{view}", inputs, lambda: stack_view(paths.root, cfg, view, recs),
                lambda: [paths.relative(paths.edof_image(view)), paths.relative(paths.edof_record(view))], force,
                run_id)


def mask_task(root: str, view: str, stacked: dict | None = None, force: bool = False, run_id: str = "") -> dict:
    from .config import load_config
    from .pipeline import mask_view
    from .project import ProjectPaths

    if stacked is not None and (b := _blocked(f"mask:{view}", [stacked])):
        return b
    paths = ProjectPaths(Path(root))
    cfg = load_config(paths.config)
    if not cfg.masking.enabled:
        return {"task": f"mask:{view}", "status": "skipped", "seconds": 0.0}

    def inputs():
        # The EDOF image itself, by its pixels: the metadata task writes EXIF into the file afterwards.
        from .pipeline import mask_source

        return _digest([], cfg.masking.model_dump(mode="json"), images=[mask_source(paths, view)])

    def outputs():
        # The silhouette where masking wrote one (the hull and poses read it): deleted, the task redoes.
        grown = paths.mask_silhouette(view)
        made = [paths.mask(view), paths.cutout_png(view)] + ([grown] if grown.is_file() else [])
        return [paths.relative(p) for p in made]

    return _run(root, f"mask:{view}", inputs, lambda: mask_view(paths.root, cfg, view), outputs, force, run_id)


def metadata_task(root: str, view: str, masked: dict | None = None, force: bool = False, run_id: str = "") -> dict:
    from .config import load_config
    from .pipeline import tag_files, tag_view
    from .project import ProjectPaths

    if masked is not None and (b := _blocked(f"metadata:{view}", [masked])):
        return b
    paths = ProjectPaths(Path(root))
    cfg = load_config(paths.config)
    if not cfg.masking.enabled:  # as `scant process` does: the metadata stage tags what masking wrote
        return {"task": f"metadata:{view}", "status": "skipped", "seconds": 0.0}
    recs = _view_records(paths.root, view)
    exposure = {k: recs[0].get(k) for k in ("exposure_us", "gain_db")} if recs else {}

    def inputs():
        # The files it tags and the record it writes, as they are: hashed again once tagged (in_place).
        files = [f for f in (*tag_files(paths, view), paths.mask_record(view)) if f.exists()]
        return _digest(files, cfg.metadata.model_dump(mode="json"), cfg.camera.model_dump(mode="json"), exposure)

    return _run(root, f"metadata:{view}", inputs, lambda: tag_view(paths.root, cfg, view, recs),
                lambda: [paths.relative(paths.mask_record(view))], force, run_id, in_place=True)


def poses_task(root: str, masked: list[dict] | None = None, force: bool = False, run_id: str = "") -> dict:
    from .config import load_config
    from .poses import estimate_poses, export_poses
    from .project import ProjectPaths

    if masked and (b := _blocked("poses", masked)):
        return b
    paths = ProjectPaths(Path(root))
    cfg = load_config(paths.config)

    def inputs():
        return _digest([paths.manifest, *paths.masks()],
                       cfg.hardware.model_dump(mode="json"), cfg.camera.model_dump(mode="json"))

    return _run(root, "poses", inputs, lambda: export_poses(paths.root, estimate_poses(paths.root)),
                lambda: [paths.relative(paths.cameras_json), paths.relative(paths.cameras_sfm)], force, run_id)


def reconstruct_task(root: str, posed: dict | None = None, force: bool = False, run_id: str = "") -> dict:
    from .config import load_config
    from .project import ProjectPaths
    from .reconstruct.model import reconstruct_project

    if posed is not None and (b := _blocked("reconstruct", [posed])):
        return b
    paths = ProjectPaths(Path(root))
    cfg = load_config(paths.config)

    def inputs():
        # The EDOF images by their pixels, as for a mask (their EXIF does not steer the model).
        return _digest([paths.cameras_json, *paths.masks()], cfg.reconstruction.model_dump(mode="json"),
                       images=paths.edof_images())

    def work():
        reconstruct_project(paths.root)
        if paths.ground_truth.is_dir():
            from .evaluate import evaluate_project

            evaluate_project(paths.root)

    return _run(root, "reconstruct", inputs, work,
                lambda: [paths.relative(paths.model_file("glb")), paths.relative(paths.model_file("obj"))], force,
                run_id)


# ------------------------------------------------------------------ the driver


def _views(root: Path) -> list[str]:
    from .project import Manifest, ProjectPaths

    paths = ProjectPaths(root)
    if not paths.config.exists() or not paths.manifest.exists():
        raise FileNotFoundError(f"{root}: not a scan project (needs scan.yaml and manifest.jsonl)")
    seen: dict[str, None] = {}
    for r in Manifest(paths.manifest).read():
        seen.setdefault(r["view"], None)
    return list(seen)


def _client(options: BatchOptions):
    from distributed import Client, LocalCluster

    if options.scheduler:
        return Client(options.scheduler, timeout="20s"), None
    # Workers are processes (the GIL), one thread each (the stages use both cores inside OpenCV);
    # the scheduler listens on localhost only, and no dashboard is opened.
    cluster = LocalCluster(n_workers=options.workers, threads_per_worker=options.threads_per_worker,
                           processes=True, host="127.0.0.1", dashboard_address=None)
    return Client(cluster), cluster


def run_batch(projects: list[Path], options: BatchOptions | None = None, progress=None) -> BatchResult:
    """Run the stages on every project; returns every task's outcome. Bad projects fail fast."""
    from distributed import as_completed

    o = options or BatchOptions()
    unknown = set(o.stages) - set(STAGES)
    if unknown:
        raise ValueError(f"unknown stage {sorted(unknown)[0]!r} (allowed: {', '.join(STAGES)})")
    plan = [(Path(p).resolve(), _views(Path(p).resolve())) for p in projects]
    t0 = time.perf_counter()
    run_id = uuid.uuid4().hex[:8]
    client, cluster = _client(o)
    result = BatchResult(workers=len(client.scheduler_info().get("workers", {})))
    futures = {}
    try:
        for root, views in plan:
            r = str(root)
            stacks = {v: client.submit(stack_task, r, v, o.force, run_id, key=f"stack-{run_id}-{r}-{v}")
                      for v in views} if "stack" in o.stages else {}
            masks = {v: client.submit(mask_task, r, v, stacks.get(v), o.force, run_id, key=f"mask-{run_id}-{r}-{v}")
                     for v in views} if "mask" in o.stages else {}
            tags = {v: client.submit(metadata_task, r, v, masks.get(v, stacks.get(v)), o.force, run_id,
                                     key=f"metadata-{run_id}-{r}-{v}")
                    for v in views} if "metadata" in o.stages else {}
            poses = client.submit(poses_task, r, list(tags.values()) or list(masks.values()) or list(stacks.values()),
                                  o.force, run_id, key=f"poses-{run_id}-{r}") if "poses" in o.stages else None
            rec = client.submit(reconstruct_task, r, poses, o.force, run_id,
                                key=f"reconstruct-{run_id}-{r}") if "reconstruct" in o.stages else None
            for f in [*stacks.values(), *masks.values(), *tags.values(), poses, rec]:
                if f is not None:
                    futures[f] = r
        total = len(futures)
        for i, fut in enumerate(as_completed(list(futures)), 1):
            out = fut.result()
            result.outcomes.append(TaskOutcome(out["task"], futures[fut], out["status"], out.get("seconds", 0.0),
                                               out.get("error")))
            if progress:
                progress(i, total, f"{Path(futures[fut]).name} {out['task']} {out['status']}")
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    result.seconds = time.perf_counter() - t0
    return result
