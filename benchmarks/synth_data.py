"""Benchmark: synthetic training samples per minute at 1024 x 1024 on 2 cores, EEVEE and Cycles in one run.

One rigged model (default: the synthetic arthropod's ground truth written as a project; or
``--model`` a project folder / .blend), prepared once, then ``--n-eevee`` and ``--n-cycles``
samples rendered by one Blender process per engine with 2 render threads, through the same worker
``scant synth-data`` runs. Reports per engine: the wall time of the process, the steady rate
(samples after the first, which pays EEVEE's shader compilation), the CPU seconds per sample
(the process's own, so other load on the machine does not inflate it) and the rate that means on
2 free cores, the same from each steady sample's own CPU seconds (the worker's ``cpu_seconds``:
what a long chunk approaches once Blender has started and compiled its shaders), and bytes per sample (picture + instance IDs + labels JSON); against replicAnt's
published 10 000 samples at 2048 x 2048 in about 5 GB (on a GPU). Prints the machine's load
average too: on a shared machine the wall times are not the machine's speed.

    .venv/bin/python benchmarks/synth_data.py [--n-eevee 4 --n-cycles 3 --size 1024 --eevee-samples 1 --cycles-samples 8]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scant_core.synthdata.generate import DEFAULT_SAMPLES, prepare_task, render_task  # noqa: E402
from scant_core.synthdata.randomize import sample_seed  # noqa: E402

REPLICANT_BYTES_PER_SAMPLE = 5e9 / 10_000  # 10 000 samples at 2048 x 2048 in about 5 GB


def _synthetic_project(root: Path) -> Path:
    from scant_core.meshio import write_labelled_ply
    from scant_core.synthetic.specimen import make_arthropod

    sp = make_arthropod(20.0, seed=0, wings=False)
    gt = root / "specimen" / "ground_truth"
    gt.mkdir(parents=True)
    write_labelled_ply(gt / "specimen.ply", sp.vertices, sp.faces, sp.labels, sp.label_names)
    (gt / "specimen.json").write_text(json.dumps({"labels": sp.label_names, **sp.info}))
    return gt.parent


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="a rigged project folder or .blend (default: the synthetic arthropod)")
    ap.add_argument("--mesh", default="model", choices=("model", "truth"))
    ap.add_argument("--n-eevee", type=int, default=4)
    ap.add_argument("--n-cycles", type=int, default=3)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--eevee-samples", type=int, default=DEFAULT_SAMPLES["eevee"], help="EEVEE temporal samples")
    ap.add_argument("--cycles-samples", type=int, default=DEFAULT_SAMPLES["cycles"], help="Cycles samples per pixel")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    console = Console(width=200)
    work = Path(tempfile.mkdtemp(prefix="scant-bench-synth-"))
    model = args.model or _synthetic_project(work)
    blend, meta = work / "model.blend", work / "model.json"
    t = time.perf_counter()
    prep = prepare_task(str(model), args.mesh, str(blend), str(meta))
    if prep["status"] == "failed":
        console.print(f"[red]{prep['error']}[/]")
        return 1
    console.print(f"prepared {model} in {time.perf_counter() - t:.1f} s; load average {os.getloadavg()}")
    results = []
    for engine, n, spp in (("eevee", args.n_eevee, args.eevee_samples), ("cycles", args.n_cycles, args.cycles_samples)):
        if n < 1:
            continue
        out = work / engine
        items = [{"name": f"s{i:06d}", "seed": sample_seed(0, i), "digest": "bench"} for i in range(n)]
        job = {"blend": str(blend), "meta": str(meta), "width": args.size, "height": args.size, "engine": engine,
               "samples": spp, "threads": args.threads, "image_format": "jpg", "jpeg_quality": 90,
               "options": {}, "out": str(out), "items": items}
        load0, cpu0, t0 = os.getloadavg()[0], _children_cpu(), time.perf_counter()
        r = render_task(job, str(work / f"{engine}.job.json"))
        wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
        if r["error"]:
            console.print(f"[red]{engine}: {r['error']}[/]")
            continue
        recs = [json.loads((out / f"{it['name']}.json").read_text()) for it in items]
        per = [r_["seconds"] for r_ in recs]
        steady = per[1:] or per
        cpu_steady = [r_["cpu_seconds"] for r_ in recs[1:] or recs]  # the worker's own CPU, per sample
        size = [sum((out / f).stat().st_size for f in (rec["image"], rec["ids"], f"{rec['name']}.json"))
                for rec in recs]
        results.append({"engine": engine, "samples": spp, "n": n, "wall_s": wall, "first_s": per[0],
                        "steady_s": sum(steady) / len(steady), "cpu_s_per_sample": cpu / n,
                        "per_min_wall": 60 * n / wall, "per_min_steady": 60 / (sum(steady) / len(steady)),
                        "per_min_2_free_cores": 60 * 2 / (cpu / n),
                        "cpu_s_steady": sum(cpu_steady) / len(cpu_steady),
                        "per_min_2_free_cores_steady": 60 * 2 / (sum(cpu_steady) / len(cpu_steady)),
                        "bytes_per_sample": sum(size) / n, "load_avg": [load0, os.getloadavg()[0]],
                        "timing_mean_s": {k: round(sum(r_["timing"].get(k, 0.0) for r_ in recs) / n, 2)
                                          for k in recs[0]["timing"]}})
    tab = Table(title=f"synthetic samples at {args.size} x {args.size}, {args.threads} threads")
    for col in ("engine", "render samples", "n", "wall s", "first s", "steady s/sample", "CPU s/sample", "per min (wall)",
                "per min (steady)", "per min on 2 free cores", "steady CPU s", "steady per min on 2 free cores",
                "KB/sample", "vs replicAnt bytes", "load avg"):
        tab.add_column(col)
    for r in results:
        tab.add_row(r["engine"], str(r["samples"]), str(r["n"]), f"{r['wall_s']:.0f}", f"{r['first_s']:.1f}", f"{r['steady_s']:.1f}",
                    f"{r['cpu_s_per_sample']:.1f}", f"{r['per_min_wall']:.2f}", f"{r['per_min_steady']:.2f}",
                    f"{r['per_min_2_free_cores']:.2f}", f"{r['cpu_s_steady']:.1f}",
                    f"{r['per_min_2_free_cores_steady']:.2f}", f"{r['bytes_per_sample'] / 1e3:.0f}",
                    f"{r['bytes_per_sample'] / REPLICANT_BYTES_PER_SAMPLE:.2f}x",
                    f"{r['load_avg'][0]:.1f}-{r['load_avg'][1]:.1f}")
    console.print(tab)
    for r in results:  # where a sample's wall time goes (the worker's own timing of each phase)
        console.print(f"{r['engine']}: mean wall seconds per phase {r['timing_mean_s']}", highlight=False)
    console.print(f"replicAnt: {REPLICANT_BYTES_PER_SAMPLE / 1e3:.0f} KB a sample at 2048 x 2048 "
                  f"({REPLICANT_BYTES_PER_SAMPLE / 4.194 / 1e3:.0f} KB per megapixel), on a GPU")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
