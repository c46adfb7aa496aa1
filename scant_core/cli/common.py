"""What every ``scant`` command shares: the consoles, exit codes, --json output and errors."""

from __future__ import annotations

import json
from pathlib import Path

from rich.console import Console

console = Console(stderr=True)
out = Console()


# Exit codes: scripts tell bad input from a hardware fault from a stage that failed.
EXIT_BAD_INPUT = 2  # a broken config, a missing file, not a project
EXIT_HARDWARE = 3  # a Tic, the scanner or a camera failed or is unplugged
EXIT_PROCESSING = 4  # a stage failed on some views or projects (the others were done)


def _emit(args, result: dict) -> None:
    """With --json, the command's result as one JSON line on stdout (messages go to stderr)."""
    if getattr(args, "json", False):
        print(json.dumps(result, default=str))


def _err(msg: str, code: int = EXIT_BAD_INPUT) -> int:
    for line in str(msg).splitlines():
        console.print(f"[bold red]error:[/] {line}", highlight=False, soft_wrap=True)
    return code


def _write_report(root: Path) -> None:
    from ..report import write_report

    try:
        r = write_report(root)
    except Exception as exc:  # noqa: BLE001 - a report that cannot be written never fails the stage
        console.print(f"[yellow]report not written:[/] {str(exc).splitlines()[0]}", highlight=False)
        return
    console.print(f"report: {r.path} ({', '.join(r.sections)})", highlight=False)
