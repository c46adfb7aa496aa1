"""Finding and talking to Tics over USB with pyusb: :class:`TicTransport` (control-out and
control-in on endpoint 0), :class:`PyUsbTransport` (pyusb, every USB failure turned into a one-line
:class:`TicError` naming the device), :func:`list_tics` and :func:`open_tic`. No interface is
claimed and ``set_configuration()`` is never called: the Tic's CDC serial interfaces belong to
``cdc_acm`` on Linux and claiming would fail with EBUSY; vendor requests to the device need
neither."""

from __future__ import annotations

import errno as _errno
from dataclasses import dataclass
from typing import Protocol

from .tic_errors import (
    LibUsbMissingError,
    TicError,
    TicNotFoundError,
    TicPermissionError,
    TicStallError,
    TicTimeoutError,
    TicUnpluggedError,
)
from .tic_protocol import PRODUCTS, REQ_IN, REQ_OUT, VENDOR_ID

UDEV_RULE = 'SUBSYSTEM=="usb", ATTRS{idVendor}=="1ffb", MODE="0666"'
UDEV_HINT = (f"install the udev rule {UDEV_RULE} in /etc/udev/rules.d/99-pololu-tic.rules, then run "
             "'sudo udevadm control --reload-rules && sudo udevadm trigger' and replug the Tic")

USB_TIMEOUT_MS = 500


class TicTransport(Protocol):
    """Vendor control transfers on endpoint 0."""

    serial_number: str
    product: str

    def control_out(self, request: int, value: int = 0, index: int = 0) -> None: ...

    def control_in(self, request: int, value: int, index: int, length: int) -> bytes: ...


def _describe_usb_error(exc, who: str) -> TicError:
    import usb.core

    code = getattr(exc, "backend_error_code", None)
    err = getattr(exc, "errno", None)
    if isinstance(exc, usb.core.USBTimeoutError) or code == -7 or err == _errno.ETIMEDOUT:
        return TicTimeoutError(f"{who}: USB request timed out; check the cable and hub power, then retry")
    if code == -4 or err == _errno.ENODEV:
        return TicUnpluggedError(f"{who}: device unplugged (no such device); reconnect it and resume the scan")
    if code == -3 or err == _errno.EACCES:
        return TicPermissionError(f"{who}: permission denied; {UDEV_HINT}")
    if code == -9 or err == _errno.EPIPE:
        return TicStallError(f"{who}: the device stalled the request (unsupported command or setting); "
                             "check the Tic model and firmware")
    if code == -6 or err == _errno.EBUSY:
        return TicError(f"{who}: device busy; close other programs using it (Pololu Tic Control Center)")
    return TicError(f"{who}: USB error {exc}")


class PyUsbTransport:
    """A Tic found through pyusb. Nothing is claimed and no configuration is set."""

    def __init__(self, device, product: str, serial_number: str):
        self.device = device
        self.product = product
        self.serial_number = serial_number

    @property
    def name(self) -> str:
        return f"Tic {self.product} #{self.serial_number}"

    @property
    def firmware_version(self) -> str:
        """The firmware version, which a Tic reports as its USB device release (bcdDevice)."""
        bcd = int(getattr(self.device, "bcdDevice", 0) or 0)
        return f"{bcd >> 8:x}.{bcd & 0xFF:02x}"

    def control_out(self, request: int, value: int = 0, index: int = 0) -> None:
        import usb.core

        try:
            self.device.ctrl_transfer(REQ_OUT, request, value, index, None, USB_TIMEOUT_MS)
        except usb.core.USBError as exc:
            raise _describe_usb_error(exc, self.name) from None

    def control_in(self, request: int, value: int, index: int, length: int) -> bytes:
        import usb.core

        try:
            data = self.device.ctrl_transfer(REQ_IN, request, value, index, length, USB_TIMEOUT_MS)
        except usb.core.USBError as exc:
            raise _describe_usb_error(exc, self.name) from None
        return bytes(data)

    def close(self) -> None:
        import usb.util

        usb.util.dispose_resources(self.device)


def _usb_find(backend=None):
    try:
        import usb.core
    except ImportError:  # pragma: no cover - pyusb is a dependency
        raise LibUsbMissingError("pyusb is not installed: pip install pyusb") from None
    try:
        return list(usb.core.find(find_all=True, idVendor=VENDOR_ID, backend=backend) or [])
    except usb.core.NoBackendError:
        raise LibUsbMissingError(
            "libusb is not installed: install it (Debian: apt-get install libusb-1.0-0) and retry") from None


def _tic_devices(backend=None):
    """(device, product name) of every Tic on the bus; other Pololu products are skipped."""
    for dev in _usb_find(backend):
        product = PRODUCTS.get(dev.idProduct)
        if product is not None:
            yield dev, product


@dataclass(frozen=True)
class TicInfo:
    product: str
    serial_number: str | None
    bus: int | None
    address: int | None
    problem: str | None = None  # why the serial number could not be read


def list_tics(backend=None) -> list[TicInfo]:
    """Every Tic on the USB bus, with a note where its serial number cannot be read."""
    out = []
    for dev, product in _tic_devices(backend):
        try:
            serial, problem = dev.serial_number, None
        except ValueError:  # "The device has no langid": no permission to open it
            serial, problem = None, f"permission denied; {UDEV_HINT}"
        except Exception as exc:  # noqa: BLE001 - usb errors differ per backend
            serial, problem = None, str(_describe_usb_error(exc, f"Tic {product}"))
        out.append(TicInfo(product, serial, dev.bus, dev.address, problem))
    return out


def open_tic(serial_number: str | None = None, backend=None) -> PyUsbTransport:
    """The Tic with this serial number (or the only Tic when None)."""
    found = []
    for dev, product in _tic_devices(backend):
        try:
            serial = dev.serial_number
        except ValueError:
            raise TicPermissionError(f"Tic {product} on bus {dev.bus} address {dev.address}: permission denied; "
                                     f"{UDEV_HINT}") from None
        except Exception as exc:  # noqa: BLE001
            raise _describe_usb_error(exc, f"Tic {product} on bus {dev.bus}") from None
        if serial_number is None or serial == serial_number:
            found.append(PyUsbTransport(dev, product, serial))
    if serial_number is not None and not found:
        raise TicNotFoundError(f"Tic #{serial_number}: not connected (see 'scant devices'); check USB and power")
    if not found:
        raise TicNotFoundError("no Tic connected; check USB and power ('scant devices' lists what is seen)")
    if serial_number is None and len(found) > 1:
        serials = ", ".join(t.serial_number for t in found)
        raise TicNotFoundError(f"{len(found)} Tics connected ({serials}): give the serial number of each axis "
                               "in hardware.<axis>.serial_number")
    return found[0]
