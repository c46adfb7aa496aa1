"""A simulated scanner at the USB level: :class:`SimulatedScannerRig` puts three simulated Tics
(``sim_firmware``: :class:`TicFirmware` on a :class:`SimClock`) on one fake pyusb bus
(``sim_usb``: :class:`FakeUsbBackend`), wired as the calibration says, and hands out the
:class:`Scanner` and the simulated camera that drive them; this module re-exports the names of
both parts."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from .sim_firmware import PHYSICS_DT, PRODUCT_IDS, Axis, SimClock, TicFirmware, default_settings
from .sim_usb import FakeTicDevice, FakeUsbBackend, array_of

# The names the single-module scant_core.hardware.simulated had without a leading underscore
# (besides those it imported from .tic).
__all__ = [
    "PHYSICS_DT", "PRODUCT_IDS", "Axis", "SimClock", "TicFirmware", "default_settings",  # sim_firmware
    "FakeTicDevice", "FakeUsbBackend", "array_of",  # sim_usb
    "SIM_SERIALS", "SimulatedScannerRig", "sim_state_dir",  # here
]

SIM_SERIALS = {"x": "00100001", "y": "00100002", "z": "00100003"}
RIG_FILE = "rig.json"
KEEPALIVE = 0x8C  # Reset Command Timeout


def sim_state_dir() -> Path:
    """Where the simulated rig that ``scant ... --simulate`` commands share keeps its state:
    ``$SCANT_SIM_STATE``, else ``simulated/`` in the user's state directory."""
    from .axis_state import default_state_dir

    env = os.environ.get("SCANT_SIM_STATE")
    return Path(env) if env else default_state_dir() / "simulated"


class SimulatedScannerRig:
    """Three simulated Tics on one fake USB bus, wired as the calibration says.

    The physical coordinate of each simulated axis counts microsteps (of the calibration's step
    mode) from the axis's true home position, and the limit switch sits exactly there, so
    :meth:`true_position` is where the mechanics really are, whatever the driver believes: the
    simulated camera photographs from there.

    :meth:`persistent` gives the rig that ``scant`` commands share: its state lives in a folder
    and is saved after every command that changes a Tic, so the next process (or one started after
    this one was killed) finds the same machine, as on real hardware.
    """

    def __init__(self, hardware, clock: SimClock | None = None, start: tuple[float, float, float] = (0.0, 0.0, -50.0),
                 product: str = "T500", folder: Path | None = None, firmwares: dict | None = None):
        from ..config import HomeDirection

        self.clock = clock or SimClock()
        self.backend = FakeUsbBackend()
        self.devices: dict[str, FakeTicDevice] = {}
        self.folder = Path(folder) if folder is not None else None
        # What one physical unit is per axis, fixed when the rig was built (the mechanics do not
        # change when the configuration does).
        self.scale: dict[str, tuple[float, float]] = {}
        updates = {}
        for axis, start_units in zip(("x", "y", "z"), start):
            cal = getattr(hardware, axis)
            serial = cal.serial_number or SIM_SERIALS[axis]
            if firmwares is not None:
                fw, self.scale[axis] = firmwares[axis]
            else:
                switches = {}
                if cal.has_limit_switch:
                    key = "forward_switch" if cal.home_direction is HomeDirection.forward else "reverse_switch"
                    switches[key] = 0.0
                physical = (start_units - cal.home_position) * cal.microsteps_per_unit
                fw = TicFirmware(product, self.clock, Axis(physical=physical, microsteps_ref=cal.microsteps,
                                                           **switches))
                self.scale[axis] = (cal.microsteps_per_unit, cal.home_position)
            self.devices[axis] = self.backend.add(fw, serial)
            updates[axis] = cal.model_copy(update={"serial_number": serial})
        self.hardware = hardware.model_copy(update=updates)
        self._state = None
        self._saved_at = -1e9
        if self.folder is not None:
            self.backend.on_command = self._after_command

    def _after_command(self, request: int) -> None:
        """Save after every command, and during a move at every 0.25 s of the Tics' time (their
        keep-alives): a killed process then loses less than the scanner's 2 s uptime slack."""
        if request != KEEPALIVE or self.clock() - self._saved_at >= 0.25:
            self.save()

    # ------------------------------------------------------------------ persistence

    @classmethod
    def persistent(cls, hardware, folder: Path | None = None, **kwargs) -> "SimulatedScannerRig":
        """The rig saved in ``folder`` (default :func:`sim_state_dir`), or a new one saved there."""
        folder = sim_state_dir() if folder is None else Path(folder)
        path = folder / RIG_FILE
        if path.is_file():
            try:
                doc = json.loads(path.read_text())
                # Time went on while no program ran: the Tics aged by as much.
                clock = SimClock(doc["clock"] + max(time.time() - doc["saved_at"], 0.0), realtime=True)
                fws = {a: (TicFirmware.restore(d["firmware"], clock), tuple(d["scale"])) for a, d in doc["axes"].items()}
                for a, d in doc["axes"].items():
                    if getattr(hardware, a).serial_number not in (None, "", d["serial"]):
                        raise ValueError(f"axis {a} is Tic #{d['serial']} in the simulated rig")
                hw = hardware.model_copy(update={a: getattr(hardware, a).model_copy(
                    update={"serial_number": d["serial"]}) for a, d in doc["axes"].items()})
                return cls(hw, clock, folder=folder, firmwares=fws)
            except (ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{path}: not a simulated rig this configuration can use ({exc}); delete the "
                                 "folder to start a new one (or set SCANT_SIM_STATE)") from None
        rig = cls(hardware, SimClock(realtime=True), folder=folder, **kwargs)
        rig.save()
        return rig

    def save(self) -> None:
        if self.folder is None:
            return
        self._saved_at = self.clock()
        doc = {"clock": self.clock(), "saved_at": time.time(),
               "axes": {a: {"serial": d.serial_number, "scale": list(self.scale[a]), "firmware": d.firmware.snapshot()}
                        for a, d in self.devices.items()}}
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = self.folder / f".{RIG_FILE}.partial"
        tmp.write_text(json.dumps(doc))
        os.replace(tmp, self.folder / RIG_FILE)

    # ------------------------------------------------------------------ faults

    def power_cycle(self, axis: str) -> None:
        """One Tic loses power and comes back (its counter is 0, its uptime starts again)."""
        self.firmware(axis).power_cycle()
        self.save()

    # ------------------------------------------------------------------ use

    def firmware(self, axis: str) -> TicFirmware:
        return self.devices[axis].firmware

    def true_position(self) -> tuple[float, float, float]:
        out = []
        for axis in ("x", "y", "z"):
            per_unit, home = self.scale[axis]
            out.append(home + self.firmware(axis).axis.physical / per_unit)
        return tuple(out)

    def scanner(self):
        from .axis_state import AxisStateStore
        from .scanner import Scanner

        # A throw-away rig keeps its axis records in memory (one store for every scanner opened on
        # it, as one computer has one state directory); a persistent one beside its own state.
        if self._state is None:
            self._state = AxisStateStore.in_memory() if self.folder is None else AxisStateStore.for_serials(
                {a: d.serial_number for a, d in self.devices.items()}, self.folder)
        state = self._state
        return Scanner.open(self.hardware, backend=self.backend, clock=self.clock, sleep=self.clock.sleep, state=state)

    def camera(self, config, **kwargs):
        """The simulated camera, photographing from where the mechanics really are."""
        from .cameras.simulated import SimulatedCamera

        return SimulatedCamera(config, pose=self.true_position, **kwargs)
