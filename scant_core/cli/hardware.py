"""The scanner's commands: ``scant devices``, ``status``, ``home``, ``move`` and ``scan``.

With ``--simulate`` every command acts on one simulated machine that persists between commands
(``SCANT_SIM_STATE``), so ``scant home``, ``scant move`` and ``scant scan`` behave as on real
hardware: homed axes stay homed, Y keeps its angle, a power-cycled Tic is noticed.
"""

from __future__ import annotations

from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from ..config import ConfigError, ScanConfig, load_config
from ..project import ProjectPaths
from .common import EXIT_HARDWARE, _emit, _err, console, out


def _rig_or_real(cfg: ScanConfig, simulate: bool):
    """(scanner, camera, rig): simulated Tics and camera, or the real devices in the config."""
    if simulate:
        from ..hardware.simulated import SimulatedScannerRig

        try:
            rig = SimulatedScannerRig.persistent(cfg.hardware)
        except ValueError as exc:
            raise ConfigError([str(exc)]) from None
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
        backend = _rig_or_real(ScanConfig(), True)[2].backend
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


def _y_text(scanner) -> str:
    y = scanner.axes["y"]
    if not y.homed:
        return f"Y not referenced ({y.lost or 'no record'}): 'scant home --y-zero-here' or '--y-is DEG'"
    return f"Y {scanner.position().y:g} deg" + (" (zero where it stands: first use)" if scanner.y_zeroed_here else "")


def cmd_home(args) -> int:
    cfg = load_config(args.config) if args.config else ScanConfig()
    scanner, camera, rig = _rig_or_real(cfg, args.simulate)
    with scanner:
        scanner.home()
        if args.y_is is not None:
            scanner.set_y(args.y_is)
        p = scanner.position()
        y = _y_text(scanner)
    out.print(f"homed: X {p.x:g} deg, Z {p.z:g} mm; {y}", highlight=False)
    return 0


def cmd_move(args) -> int:
    cfg = load_config(args.config) if args.config else ScanConfig()
    scanner, camera, rig = _rig_or_real(cfg, args.simulate)
    with scanner:
        if args.home:
            scanner.home()
        p = scanner.move(x=args.x, y=args.y, z=args.z)
    out.print(f"at X {p.x:g} deg, Y {p.y:g} deg, Z {p.z:g} mm", highlight=False)
    return 0


def cmd_status(args) -> int:
    from ..hardware.status import scanner_status

    cfg = load_config(args.config) if args.config else ScanConfig()
    scanner, camera, rig = _rig_or_real(cfg, args.simulate)
    report = scanner_status(scanner, camera if args.camera or rig is not None else None)
    if args.json:
        _emit(args, report)
        return 0
    t = Table(title="scanner" + (" (simulated)" if rig is not None else ""))
    for col in ("axis", "position", "homed", "energized", "uncertain", "step mode read / config",
                "current read / config", "max speed", "accel"):
        t.add_column(col)
    for name, a in report["axes"].items():
        t.add_row(name.upper(), f"{a['position']:g} {a['unit']}", "yes" if a["homed"] else f"no ({a['why'] or '-'})",
                  "yes" if a["energized"] else "no", "yes" if a["position_uncertain"] else "no",
                  f"1/{a['step_mode_read']} / 1/{a['step_mode_config']}",
                  f"{a['current_ma_read']} / {a['current_ma_config']} mA",
                  f"{a['max_speed_read']:g} / {a['max_speed_config']:g} {a['unit']}/s",
                  f"{a['accel_read']:g} / {a['accel_config']:g} {a['unit']}/s^2")
    out.print(t)
    cam = report.get("camera")
    if cam:
        out.print("camera: " + ", ".join(f"{k} {v}" for k, v in cam.items()), highlight=False)
    return 0


def cmd_selftest(args) -> int:
    from ..hardware.selftest import run_selftest

    cfg = load_config(args.config) if args.config else ScanConfig()
    scanner, camera, rig = _rig_or_real(cfg, args.simulate)
    report = run_selftest(scanner, None if args.no_camera else camera, cfg, Path(args.out))
    for c in report.checks:
        mark = "[yellow]skip[/]" if c.skipped else "[green]pass[/]" if c.passed else "[bold red]FAIL[/]"
        console.print(f"{mark} {c.name}: {c.detail}", highlight=False, soft_wrap=True)
    console.print(f"{'passed' if report.passed else 'FAILED'}; report: {report.path}", highlight=False)
    _emit(args, report.to_dict() | {"report": str(report.path)})
    return 0 if report.passed else EXIT_HARDWARE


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
    st = sub.add_parser("status", help="each axis's position, homed, energized, and the settings read back from "
                        "its Tic beside the configured ones; the camera's reported settings")
    st.add_argument("--config", help="scan.yaml with the hardware calibration")
    st.add_argument("--simulate", action="store_true", help="the simulated scanner (persists between commands)")
    st.add_argument("--camera", action="store_true", help="also open the camera and read its settings")
    st.add_argument("--json", action="store_true", help="print the status as one JSON line")
    st.set_defaults(func=cmd_status)
    t = sub.add_parser("selftest", help="check a scanner before its first scan: Tics and their read-back settings, "
                       "limit switches, homing repeatability and lost steps, Z backlash with the camera, camera "
                       "settings, disk space; writes selftest.json")
    t.add_argument("--config", help="scan.yaml with the hardware calibration and camera")
    t.add_argument("--simulate", action="store_true", help="the simulated scanner (persists between commands)")
    t.add_argument("--out", default=".", help="folder for selftest.json (default: here)")
    t.add_argument("--no-camera", action="store_true", help="skip the camera checks (backlash, settings)")
    t.add_argument("--json", action="store_true", help="print the report as one JSON line")
    t.set_defaults(func=cmd_selftest)
    h = sub.add_parser("home", help="home the X and Z axes on their limit switches (Y keeps its recorded angle)")
    h.add_argument("--config", help="scan.yaml with the hardware calibration")
    h.add_argument("--simulate", action="store_true", help="the simulated scanner (persists between commands)")
    yg = h.add_mutually_exclusive_group()
    yg.add_argument("--y-is", type=float, metavar="DEG", help="Y has no switch: declare the angle it stands at now")
    yg.add_argument("--y-zero-here", dest="y_is", action="store_const", const=0.0,
                    help="Y has no switch: call where it stands now 0 deg")
    h.set_defaults(func=cmd_home)
    mv = sub.add_parser("move", help="move axes to positions in degrees / millimetres")
    mv.add_argument("--x", type=float)
    mv.add_argument("--y", type=float)
    mv.add_argument("--z", type=float)
    mv.add_argument("--config")
    mv.add_argument("--home", action="store_true", help="home first")
    mv.add_argument("--simulate", action="store_true", help="the simulated scanner (persists between commands)")
    mv.set_defaults(func=cmd_move)
    sc = sub.add_parser("scan", help="run a scan (every view a focus stack) into a project folder")
    sc.add_argument("config", nargs="?", help="scan.yaml")
    sc.add_argument("--out", help="project folder (default: the project name)")
    sc.add_argument("--resume", metavar="DIR", help="finish an interrupted scan in DIR")
    sc.add_argument("--simulate", action="store_true", help="simulated Tics and camera")
    sc.add_argument("--json", action="store_true", help="print the result as one JSON line")
    sc.set_defaults(func=cmd_scan)
