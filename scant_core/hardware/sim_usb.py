"""A fake pyusb bus of simulated Tics: :class:`FakeUsbBackend` is a real ``usb.backend.IBackend``,
so tests pass it as ``backend=`` and the whole pyusb code path (device enumeration, string
descriptors for the serial number, control transfers) runs unchanged; each
:class:`FakeTicDevice` holds a :class:`TicFirmware` and injects faults: unplug (now or after N
transfers), timeouts, stalls, permission denied (a switch that never triggers is the
:class:`Axis`'s ``switch_broken``)."""

from __future__ import annotations

import errno
import struct
from dataclasses import dataclass

import usb.backend
import usb.core

from .sim_firmware import PRODUCT_IDS, TicFirmware


@dataclass
class FakeTicDevice:
    """One USB device on the fake bus."""

    firmware: TicFirmware
    serial_number: str
    bus: int = 1
    address: int = 1
    plugged: bool = True
    permission: bool = True
    unplug_after_transfers: int | None = None
    timeout_next: int = 0  # this many next transfers time out
    stall_next: int = 0  # this many next transfers stall
    bcd_device: int = 0x0109  # the firmware version, as the USB device release

    @property
    def product_id(self) -> int:
        return PRODUCT_IDS[self.firmware.product]

    def unplug(self) -> None:
        self.plugged = False
        self.firmware.energized = False  # power goes with the cable


class _DeviceDescriptor:
    def __init__(self, dev: FakeTicDevice):
        self.bLength, self.bDescriptorType, self.bcdUSB = 18, 1, 0x0200
        self.bDeviceClass, self.bDeviceSubClass, self.bDeviceProtocol = 0xEF, 2, 1
        self.bMaxPacketSize0 = 64
        self.idVendor, self.idProduct, self.bcdDevice = 0x1FFB, dev.product_id, dev.bcd_device
        self.iManufacturer, self.iProduct, self.iSerialNumber = 1, 2, 3
        self.bNumConfigurations = 1
        self.bus, self.address = dev.bus, dev.address
        self.port_number, self.port_numbers, self.speed = dev.address, (dev.address,), 2


class _ConfigDescriptor:
    bLength, bDescriptorType, wTotalLength, bNumInterfaces = 9, 2, 9, 0
    bConfigurationValue, iConfiguration, bmAttributes, bMaxPower = 1, 0, 0x80, 50
    extra_descriptors: list = []


def _usb_error(msg: str, code: int, err: int) -> usb.core.USBError:
    if code == -7:
        return usb.core.USBTimeoutError(msg, code, err)
    return usb.core.USBError(msg, code, err)


class FakeUsbBackend(usb.backend.IBackend):
    """A pyusb backend whose bus holds simulated Tics."""

    def __init__(self, devices: list[FakeTicDevice] | None = None):
        self.devices: list[FakeTicDevice] = list(devices or [])
        self.set_configuration_calls = 0
        self.on_command = None  # called after every OUT request

    def add(self, firmware: TicFirmware, serial_number: str) -> FakeTicDevice:
        dev = FakeTicDevice(firmware, serial_number, address=len(self.devices) + 2)
        self.devices.append(dev)
        return dev

    def enumerate_devices(self):
        return iter([d for d in self.devices if d.plugged])

    def get_device_descriptor(self, dev):
        return _DeviceDescriptor(dev)

    def get_configuration_descriptor(self, dev, config):
        return _ConfigDescriptor()

    def open_device(self, dev):
        if not dev.plugged:
            raise _usb_error("No such device (it may have been disconnected)", -4, errno.ENODEV)
        if not dev.permission:
            raise _usb_error("Access denied (insufficient permissions)", -3, errno.EACCES)
        return dev

    def close_device(self, dev_handle):
        pass

    def get_configuration(self, dev_handle):
        return 1

    def set_configuration(self, dev_handle, config_value):
        # Real Tics: the CDC interfaces are held by cdc_acm and this fails with EBUSY.
        self.set_configuration_calls += 1
        raise _usb_error("Resource busy", -6, errno.EBUSY)

    def _fault(self, dev: FakeTicDevice):
        if dev.unplug_after_transfers is not None:
            if dev.unplug_after_transfers <= 0:
                dev.unplug()
                dev.unplug_after_transfers = None
            else:
                dev.unplug_after_transfers -= 1
        if not dev.plugged:
            raise _usb_error("No such device (it may have been disconnected)", -4, errno.ENODEV)
        if dev.timeout_next > 0:
            dev.timeout_next -= 1
            raise _usb_error("Operation timed out", -7, errno.ETIMEDOUT)
        if dev.stall_next > 0:
            dev.stall_next -= 1
            raise _usb_error("Pipe error", -9, errno.EPIPE)

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        dev: FakeTicDevice = dev_handle
        if bmRequestType == 0x80 and bRequest == 6:  # GET_DESCRIPTOR (strings)
            if not dev.plugged:
                raise _usb_error("No such device (it may have been disconnected)", -4, errno.ENODEV)
            kind, idx = wValue >> 8, wValue & 0xFF
            if kind != 3:
                raise _usb_error("Pipe error", -9, errno.EPIPE)
            if idx == 0:
                payload = struct.pack("<BBH", 4, 3, 0x0409)
            else:
                text = {1: "Pololu Corporation", 2: f"Tic {dev.firmware.product} Stepper Motor Controller",
                        3: dev.serial_number}.get(idx, "")
                raw = text.encode("utf-16-le")
                payload = bytes([2 + len(raw), 3]) + raw
            n = min(len(payload), len(data))
            data[:n] = array_of(payload[:n])
            return n
        self._fault(dev)
        dev.firmware.transfers += 1
        if bmRequestType == 0x40:
            if not dev.firmware.control_out(bRequest, wValue, wIndex):
                raise _usb_error("Pipe error", -9, errno.EPIPE)
            if self.on_command is not None:
                self.on_command(bRequest)
            return 0
        if bmRequestType == 0xC0:
            block = dev.firmware.control_in(bRequest, wValue, wIndex, len(data))
            if block is None:
                raise _usb_error("Pipe error", -9, errno.EPIPE)
            data[:len(block)] = array_of(block)
            return len(block)
        raise _usb_error("Pipe error", -9, errno.EPIPE)


def array_of(payload: bytes):
    import array

    return array.array("B", payload)
