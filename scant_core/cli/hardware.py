"""The scanner's commands: ``scant devices``, ``home``, ``move`` and ``scan``."""

from __future__ import annotations

from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from ..config import ConfigError, ScanConfig, load_config
from ..project import ProjectPaths
from .common import _emit, _err, console, out


def _rig_or_real(cfg: ScanConfig, simulate: bool):
    """(scanner, camera, rig): simulated Tics and camera, or the real devices in the config."""
    if simulate:
        from ..hardware.simulated import SimulatedScannerRig

        rig = SimulatedScannerRig(cfg.hardware)
        return rig.scanner(), rig.camera(cfg), rig
    from ..hardware.cameras import open_camera
    from ..hardware.scanner import Scanner

    if cfg.camera.backend.value == "simulated":
        raise ConfigError(["camera.backend is 'simulated': pass --simulate, or set the real camera's backend"])
    return Scanner.open(cfg.hardware), open_camera(cfg), None


def cmd_devices(args) -> int:
    from ..hardware.tic import PRODUCTS, list_tics

    backend = None
    if args.simulate:
        from ..hardware.simulated import SimulatedScannerRig

        backend = SimulatedScannerRig(ScanConfig().hardware).backend
    t = Table(title="Tic stepper controllers" + (" (simulated)" if args.simulate else ""))
    for col in ("product", "serial", "bus/address", "state"):
        t.add_column(col)
    tics = list_tics(backend=backend)
    for info in tics:
        state = info.problem or ""
        if info.serial_number and not info.problem:
            from ..hardware.tic import Tic, open_tic

            st = Tic(open_tic(info.serial_number, backend=backend)).status()
            state = f"{st.operation_state.name.lower()}, position {st.current_position}"
        t.add_row(info.product, info.serial_number or "?", f"{info.bus}/{info.address}", state)
    out.print(t)
    if not tics:
        out.print(f"no Tics found (vendor 0x1ffb, products {', '.join(PRODUCTS.values())}); check USB and power")
    return 0


def cmd_home(args) -> int:
    cfg = load_config(args.config) if args.config else ScanConfig()
    scanner, camera, rig = _rig_or_real(cfg, args.simulate)
    with scanner:
        scanner.home()
        p = scanner.position()
    out.print(f"homed: X {p.x:g} deg, Y {p.y:g} deg, Z {p.z:g} mm", highlight=False)
    return 0


def cmd_move(args) -> int:
    cfg = load_config(args.config) if args.config else ScanConfig()
    scanner, camera, rig = _rig_or_real(cfg, args.simulate)
    with scanner:
        if rig is not None or args.home:
            scanner.home()  # a fresh simulated rig always starts unhomed
        else:
            for ax in scanner.axes.values():
                ax.homed = ax.homed or not ax.tic.status().position_uncertain
        p = scanner.move(x=args.x, y=args.y, z=args.z)
    out.print(f"at X {p.x:g} deg, Y {p.y:g} deg, Z {p.z:g} mm", highlight=False)
    return 0


def cmd_scan(args) -> int:
    from ..scanning import ScanError, ScanRunner

    if args.resume:
        root = Path(args.resume)
        cfg = load_config(ProjectPaths(root).config)
    else:
        if not args.config:
            return _err("give a scan.yaml, or --resume DIR")
        cfg = load_config(args.config)
        root = Path(args.out or cfg.project_name)
        if ProjectPaths(root).manifest.exists():
            return _err(f"{root}: already holds a scan; resume it with 'scant scan --resume {root}'")
    scanner, camera, rig = _rig_or_real(cfg, args.simulate)
    total = len(cfg.views()) * len(cfg.slices())
    with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console) as bar:
        task = bar.add_task("scan", total=total)

        def events(e):
            if e.kind in ("start", "capture"):
                bar.update(task, completed=e.done, description=f"{e.view or 'scan'} {e.slice or ''}")
            elif e.kind == "retry":
                console.print(f"[yellow]retry:[/] {e.view}/{e.slice}: {e.message}", highlight=False)

        from ..pipeline import view_stages
        from ..scanning import ViewProcessor

        processing = cfg.stacking.enabled or cfg.masking.enabled
        processor = ViewProcessor([view_stages(root, cfg)] if processing else [], max_pending=2)
        try:
            result = ScanRunner(cfg, root, scanner, camera, events=events, processor=processor).run()
        except ScanError as exc:
            return _err(str(exc))
        finally:
            processor.close()
    console.print(f"{result.state}: {result.captured_now} captures taken now, {result.already_done} already on disk, "
                  f"{result.planned} planned, in {root} ({result.seconds:.1f} s)", highlight=False)
    _emit(args, {"state": result.state, "captured_now": result.captured_now, "already_done": result.already_done,
                 "planned": result.planned, "project": str(root), "seconds": result.seconds})
    return 0


def add_parsers(sub) -> None:
    dv = sub.add_parser("devices", help="list connected Tic controllers with serial numbers and state")
    dv.add_argument("--simulate", action="store_true", help="list the simulated scanner's Tics")
    dv.set_defaults(func=cmd_devices)
    h = sub.add_parser("home", help="home the X and Z axes on their limit switches")
    h.add_argument("--config", help="scan.yaml with the hardware calibration")
    h.add_argument("--simulate", action="store_true")
    h.set_defaults(func=cmd_home)
    mv = sub.add_parser("move", help="move axes to positions in degrees / millimetres")
    mv.add_argument("--x", type=float)
    mv.add_argument("--y", type=float)
    mv.add_argument("--z", type=float)
    mv.add_argument("--config")
    mv.add_argument("--home", action="store_true", help="home first")
    mv.add_argument("--simulate", action="store_true")
    mv.set_defaults(func=cmd_move)
    sc = sub.add_parser("scan", help="run a scan (every view a focus stack) into a project folder")
    sc.add_argument("config", nargs="?", help="scan.yaml")
    sc.add_argument("--out", help="project folder (default: the project name)")
    sc.add_argument("--resume", metavar="DIR", help="finish an interrupted scan in DIR")
    sc.add_argument("--simulate", action="store_true", help="simulated Tics and camera")
    sc.add_argument("--json", action="store_true", help="print the result as one JSON line")
    sc.set_defaults(func=cmd_scan)
