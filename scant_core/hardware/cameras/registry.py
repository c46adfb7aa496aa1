"""Which camera backend a configuration names: a registry of name -> factory, resolved on first use.

The built-in backends are listed as ``"module:function"`` strings, so
nothing here (nor in :mod:`.base`) imports a backend: a backend's module,
and the optional package it drives (python-gphoto2, rotpy), is imported
only when a configuration chooses it. A factory takes ``(config, pose)``
and returns an unopened :class:`~.base.Camera`; ``pose`` is the simulated
gimbal position, which only the simulated backend uses.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable

from .base import Camera, CameraError

Factory = Callable[..., Camera]


@dataclass
class _Entry:
    target: str | Factory  # "package.module:function", or the factory itself
    install: str  # what to install when the backend's module cannot be imported


_BACKENDS: dict[str, _Entry] = {}


def register_backend(name: str, factory: str | Factory, install: str = "", replace: bool = False) -> None:
    """Make ``name`` a camera backend: ``factory`` is a callable ``(config, pose) -> Camera`` or a
    ``"module:function"`` naming one (imported on first use). ``install`` says what to install if
    that import fails."""
    if name in _BACKENDS and not replace:
        raise ValueError(f"camera backend {name!r} is already registered")
    _BACKENDS[name] = _Entry(factory, install)


def backend_names() -> list[str]:
    return sorted(_BACKENDS)


def backend_factory(name: str) -> Factory:
    """The factory for ``name``, importing its module the first time; a one-line CameraError when the
    backend is not known or its module (or a package it needs) cannot be imported."""
    entry = _BACKENDS.get(name)
    if entry is None:
        raise CameraError(f"camera.backend {name!r} is not known (known: {', '.join(backend_names())})")
    if callable(entry.target):
        return entry.target
    module, _, attr = entry.target.partition(":")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except ImportError as exc:
        missing = exc.name or str(exc)
        hint = f"; {entry.install}" if entry.install else ""
        raise CameraError(f"camera.backend {name!r}: cannot import {missing}{hint}") from None
    entry.target = factory  # resolved once
    return factory


def open_camera(config, pose=None) -> Camera:
    """The camera the configuration names. ``pose`` feeds the simulated camera its gimbal position."""
    backend = config.camera.backend
    return backend_factory(getattr(backend, "value", backend))(config, pose)


_PACKAGE = __name__.rpartition(".")[0]
register_backend("simulated", f"{_PACKAGE}.simulated:from_config")
register_backend("opencv", f"{_PACKAGE}.opencv:from_config",
                 install="install OpenCV (pip install opencv-contrib-python-headless)")
register_backend("gphoto2", f"{_PACKAGE}.gphoto:from_config", install="install python-gphoto2 (pip install gphoto2)")
register_backend("spinnaker", f"{_PACKAGE}.spinnaker:from_config",
                 install="install rotpy (pip install rotpy; it bundles the Spinnaker runtime)")
