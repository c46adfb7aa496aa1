"""The ``scant`` command: :func:`main` and :func:`build_parser`; each command group lives in its own module."""

from __future__ import annotations

import argparse

from ..config import ConfigError
from ..project import ProjectError
from . import animate, batch, configure, demo, export, hardware, processing, reconstruction, rig, synthdata
from .common import EXIT_BAD_INPUT, EXIT_HARDWARE, EXIT_PROCESSING, _err, console

__all__ = ["EXIT_BAD_INPUT", "EXIT_HARDWARE", "EXIT_PROCESSING", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scant", description="Scan small specimens into textured 3D models.")
    sub = p.add_subparsers(dest="command", required=True)
    # the order of scant --help
    for group in (configure, hardware, processing, batch, reconstruction, export, rig, animate, synthdata, demo):
        group.add_parsers(sub)
    return p


def _describe(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Every command's --help opens with what it does and writes where (its one-line help)."""
    for action in parser._subparsers._group_actions if parser._subparsers else []:
        for choice in action._choices_actions:
            sp = action.choices[choice.dest]
            sp.description = sp.description or choice.help
            _describe(sp)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _describe(build_parser()).parse_args(argv)
    if getattr(args, "command", None) == "demo" and args.seed is None and not args.config:
        args.seed = 0
    try:
        return args.func(args)
    except (ConfigError, ProjectError, FileExistsError) as exc:
        return _err(str(exc))
    except RuntimeError as exc:  # hardware errors are one line naming the device
        from ..hardware.cameras.base import CameraError
        from ..hardware.scanner import ScannerError
        from ..hardware.tic import TicError

        if isinstance(exc, (TicError, ScannerError, CameraError)):
            return _err(str(exc), EXIT_HARDWARE)
        raise
    except KeyboardInterrupt:
        console.print("interrupted; everything captured so far is on disk and listed in manifest.jsonl")
        return 130
