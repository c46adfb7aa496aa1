"""A simulated scanner at the USB level: :class:`SimulatedScannerRig` puts three simulated Tics
(``sim_firmware``: :class:`TicFirmware` on a :class:`SimClock`) on one fake pyusb bus
(``sim_usb``: :class:`FakeUsbBackend`), wired as the calibration says, and hands out the
:class:`Scanner` and the simulated camera that drive them; this module re-exports the names of
both parts."""

from __future__ import annotations

from .sim_firmware import PHYSICS_DT, PRODUCT_IDS, Axis, SimClock, TicFirmware, default_settings
from .sim_usb import FakeTicDevice, FakeUsbBackend, array_of

# The names the single-module scant_core.hardware.simulated had without a leading underscore
# (besides those it imported from .tic).
__all__ = [
    "PHYSICS_DT", "PRODUCT_IDS", "Axis", "SimClock", "TicFirmware", "default_settings",  # sim_firmware
    "FakeTicDevice", "FakeUsbBackend", "array_of",  # sim_usb
    "SIM_SERIALS", "SimulatedScannerRig",  # here
]

SIM_SERIALS = {"x": "00100001", "y": "00100002", "z": "00100003"}


class SimulatedScannerRig:
    """Three simulated T500s on one fake USB bus, wired as the calibration says.

    The physical coordinate of each simulated axis counts microsteps from the
    axis's true home position, and the limit switch sits exactly there, so
    :meth:`true_position` is where the mechanics really are, whatever the
    driver believes: the simulated camera photographs from there.
    """

    def __init__(self, hardware, clock: SimClock | None = None, start: tuple[float, float, float] = (0.0, 0.0, -50.0),
                 product: str = "T500"):
        from ..config import HomeDirection

        self.clock = clock or SimClock()
        self.backend = FakeUsbBackend()
        self.devices: dict[str, FakeTicDevice] = {}
        updates = {}
        for axis, start_units in zip(("x", "y", "z"), start):
            cal = getattr(hardware, axis)
            switches = {}
            if cal.has_limit_switch:
                key = "forward_switch" if cal.home_direction is HomeDirection.forward else "reverse_switch"
                switches[key] = 0.0
            physical = (start_units - cal.home_position) * cal.microsteps_per_unit
            fw = TicFirmware(product, self.clock, Axis(physical=physical, **switches))
            serial = cal.serial_number or SIM_SERIALS[axis]
            self.devices[axis] = self.backend.add(fw, serial)
            updates[axis] = cal.model_copy(update={"serial_number": serial})
        self.hardware = hardware.model_copy(update=updates)

    def firmware(self, axis: str) -> TicFirmware:
        return self.devices[axis].firmware

    def true_position(self) -> tuple[float, float, float]:
        out = []
        for axis in ("x", "y", "z"):
            cal = getattr(self.hardware, axis)
            out.append(cal.home_position + self.firmware(axis).axis.physical / cal.microsteps_per_unit)
        return tuple(out)

    def scanner(self):
        from .scanner import Scanner

        return Scanner.open(self.hardware, backend=self.backend, clock=self.clock, sleep=self.clock.sleep)

    def camera(self, config, **kwargs):
        """The simulated camera, photographing from where the mechanics really are."""
        from .cameras.simulated import SimulatedCamera

        return SimulatedCamera(config, pose=self.true_position, **kwargs)
