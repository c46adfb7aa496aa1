"""The operators' shared shape: read the settings, call one function, report in one line."""


def scant_errors() -> tuple[type[BaseException], ...]:
    """The errors scant raises for bad input or hardware trouble: each is one line naming what to do."""
    from scant_core.config import ConfigError
    from scant_core.hardware.cameras.base import CameraError
    from scant_core.hardware.scanner import ScannerError
    from scant_core.hardware.tic import TicError
    from scant_core.postprocess.pin import PinNotFoundError
    from scant_core.scanning import ScanError

    from ..postprocess.mesh import PostprocessError

    return (PostprocessError, PinNotFoundError, ConfigError, CameraError, ScannerError, TicError, ScanError,
            OSError, ValueError)


class ScantOperator:
    """Runs ``run(context, settings)``; a scant error becomes a one-line report and CANCELLED, not a traceback."""

    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        settings = context.scene.scant
        try:
            message = self.run(context, settings)
        except scant_errors() as exc:
            settings.status = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            self.report({"ERROR"}, settings.status)
            return {"CANCELLED"}
        if message:
            settings.status = message
            self.report({"INFO"}, message)
        return {"FINISHED"}
