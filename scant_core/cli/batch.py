"""``scant batch``: many projects on a Dask cluster."""

from __future__ import annotations

import json
from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from ..batch import STAGES
from .common import EXIT_PROCESSING, _err, _write_report, console


def cmd_batch(args) -> int:
    from ..batch import BatchOptions, run_batch

    stages = tuple(s.strip() for s in args.stages.split(",") if s.strip())
    opts = BatchOptions(scheduler=args.scheduler, workers=args.workers, stages=stages, force=args.force)
    with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console) as bar:
        task = bar.add_task("batch", total=None)

        def progress(done, total, what):
            bar.update(task, total=total, completed=done, description=what)

        try:
            result = run_batch([Path(p) for p in args.projects], opts, progress=progress)
        except (FileNotFoundError, ValueError) as exc:
            return _err(str(exc))
    for f in result.summary()["failures"]:
        console.print(f"[yellow]{Path(f['project']).name} {f['task']}:[/] {f['error']}", highlight=False)
    if not args.no_report:
        for p in args.projects:
            _write_report(Path(p))
    s = result.summary()
    if args.json:
        print(json.dumps(s))
    else:
        console.print(f"{s['done']} tasks done, {s['skipped']} already done, {s['failed']} failed, "
                      f"{s['blocked']} blocked, on {s['workers']} workers in {s['seconds']:.1f} s", highlight=False)
    return EXIT_PROCESSING if s["failed"] or s["blocked"] else 0


def add_parsers(sub) -> None:
    bt = sub.add_parser("batch", help="process many projects on a Dask cluster (one task per view for stacking, "
                        "masking and camera metadata, one per project for poses and reconstruction); writes each "
                        "project's edof/, masks/, cutouts/, cameras/, model/, report/ and batch/ (done/ records "
                        "and log.jsonl)")
    bt.add_argument("projects", nargs="+", help="project folders (on storage every worker sees)")
    bt.add_argument("--scheduler", help="tcp://HOST:PORT of a running Dask scheduler (default: a local cluster "
                    "on 127.0.0.1)")
    bt.add_argument("--workers", type=int, default=2, help="worker processes of the local cluster")
    bt.add_argument("--stages", default=",".join(STAGES), help="comma-separated subset of "
                    f"{', '.join(STAGES)}")
    bt.add_argument("--force", action="store_true", help="redo tasks whose inputs have not changed")
    bt.add_argument("--no-report", action="store_true", help="do not write report/index.html")
    bt.add_argument("--json", action="store_true", help="print the summary as JSON")
    bt.set_defaults(func=cmd_batch)
