"""Tic protocol and driver, through the real pyusb code path and a simulated Tic."""

import struct

import pytest
import usb.core

from scant_core.hardware import tic as T
from scant_core.hardware.simulated import Axis, FakeUsbBackend, SimClock, TicFirmware
from scant_core.hardware.tic import (
    Command,
    OperationState,
    Tic,
    TicErrorBits,
    TicStatus,
    list_tics,
    open_tic,
)


class RecordingTransport:
    product, serial_number = "T500", "00000001"

    def __init__(self):
        self.out, self.inn = [], []

    def control_out(self, request, value=0, index=0):
        self.out.append((request, value, index))

    def control_in(self, request, value, index, length):
        self.inn.append((request, value, index, length))
        return bytes(length)


COMMAND_TABLE = [
    ("set_target_position", (-2,), [(0xE0, 0xFFFE, 0xFFFF)]),
    ("set_target_velocity", (123456789,), [(0xE3, 0xCD15, 0x075B)]),
    ("set_target_velocity", (-500_000_000,), [(0xE3, 0x9B00, 0xE232)]),
    ("halt_and_set_position", (70000,), [(0xEC, 0x1170, 0x0001)]),
    ("halt_and_hold", (), [(0x89, 0, 0)]),
    ("go_home", (False,), [(0x97, 0, 0)]),
    ("go_home", (True,), [(0x97, 1, 0)]),
    ("reset_command_timeout", (), [(0x8C, 0, 0)]),
    ("deenergize", (), [(0x86, 0, 0)]),
    ("energize", (), [(0x85, 0, 0)]),
    ("exit_safe_start", (), [(0x83, 0, 0)]),
    ("enter_safe_start", (), [(0x8F, 0, 0)]),
    ("reset", (), [(0xB0, 0, 0)]),
    ("reinitialize", (), [(0x10, 0, 0)]),
    ("clear_driver_error", (), [(0x8A, 0, 0)]),
    ("set_max_speed", (500_000_000,), [(0xE6, 0x6500, 0x1DCD)]),
    ("set_starting_speed", (1000,), [(0xE5, 1000, 0)]),
    ("set_max_accel", (40000,), [(0xEA, 0x9C40, 0)]),
    ("set_max_decel", (0,), [(0xE9, 0, 0)]),
    ("set_step_mode", (8,), [(0x94, 3, 0)]),
    ("set_current_limit", (343,), [(0x91, 3, 0)]),
    ("set_decay_mode", (1,), [(0x92, 1, 0)]),
    ("set_setting", (0x09, b"\xe8\x03"), [(0x13, 0xE8, 0x09), (0x13, 0x03, 0x0A)]),
]


@pytest.mark.parametrize("method, args, expected", COMMAND_TABLE)
def test_command_bytes_match_the_protocol_tables(method, args, expected):
    tr = RecordingTransport()
    getattr(Tic(tr), method)(*args)
    assert tr.out == expected


def test_reads_use_block_read_format():
    tr = RecordingTransport()
    tic = Tic(tr)
    tic.status()
    tic.status(clear_errors_occurred=True)
    tic.get_setting(0x09, 2)
    assert tr.inn == [(0xA1, 0, 0, 0x55), (0xA2, 0, 0, 0x55), (0xA8, 0, 0x09, 2)]


def test_requests_reach_the_device_as_vendor_control_transfers():
    seen = []

    class Spy(FakeUsbBackend):
        def ctrl_transfer(self, h, bmRequestType, bRequest, wValue, wIndex, data, timeout):
            if bRequest != 6:
                seen.append((bmRequestType, bRequest, wValue, wIndex, len(data)))
            return super().ctrl_transfer(h, bmRequestType, bRequest, wValue, wIndex, data, timeout)

    b = Spy()
    b.add(TicFirmware("T500"), "00000042")
    tic = Tic(open_tic(backend=b))
    tic.set_target_position(-2)
    tic.status()
    assert seen == [(0x40, 0xE0, 0xFFFE, 0xFFFF, 0), (0xC0, 0xA1, 0, 0, 0x55)]
    assert b.set_configuration_calls == 0


def test_variables_block_decodes_at_documented_offsets():
    block = bytearray(0x55)
    block[0x00] = 10
    block[0x01] = 0b10101  # energized, forward limit, homing
    struct.pack_into("<H", block, 0x02, (1 << 6) | (1 << 1))
    struct.pack_into("<I", block, 0x04, 1 << 17)
    block[0x09] = 1
    struct.pack_into("<i", block, 0x0A, -123456)
    struct.pack_into("<i", block, 0x0E, -7)
    for off, val in ((0x12, 11), (0x16, 22), (0x1A, 33), (0x1E, 44), (0x2E, 55)):
        struct.pack_into("<I", block, off, val)
    struct.pack_into("<i", block, 0x22, -2_000_000)
    struct.pack_into("<i", block, 0x26, 300)
    struct.pack_into("<i", block, 0x2A, -99)
    block[0x32] = 4
    struct.pack_into("<H", block, 0x33, 12345)
    struct.pack_into("<I", block, 0x35, 987654)
    block[0x47], block[0x49], block[0x4A], block[0x4B], block[0x4C] = 0b1000, 3, 5, 1, 2
    st = TicStatus.decode(bytes(block))
    assert st.operation_state is OperationState.NORMAL
    assert st.energized and st.forward_limit_active and st.homing_active and not st.reverse_limit_active
    assert st.errors == TicErrorBits.COMMAND_TIMEOUT | TicErrorBits.MOTOR_DRIVER_ERROR
    assert st.errors_occurred == 1 << 17
    assert (st.target_position, st.target_velocity, st.current_position, st.current_velocity) == (-123456, -7,
                                                                                                  -2_000_000, 300)
    assert (st.starting_speed, st.max_speed, st.max_decel, st.max_accel, st.time_since_last_step) == (11, 22, 33, 44,
                                                                                                      55)
    assert (st.acting_target_position, st.reset_cause, st.vin_mv, st.uptime_ms) == (-99, 4, 12345, 987654)
    assert (st.digital_readings, st.step_mode, st.current_limit_code, st.decay_mode, st.input_state) == (8, 3, 5,
                                                                                                         1, 2)
    assert st.microsteps == 8
    assert T.encode_variables(st) == bytes(block)
    with pytest.raises(T.TicError, match="85"):
        TicStatus.decode(bytes(10))


# The documented ranges (Pololu's user's guide; ../shared/reference/tic-usb-protocol.md), not the driver's.
DOCUMENTED_TOP_MICROSTEPS = {"T500": 8, "T834": 32, "T825": 32, "N825": 32, "T249": 32, "36v4": 256}
DOCUMENTED_MA_PER_CODE = {"T834": 32, "T825": 32, "N825": 32, "T249": 40, "36v4": 9095 / 127}


@pytest.mark.parametrize("model", sorted(DOCUMENTED_TOP_MICROSTEPS))
def test_each_models_step_modes_and_current_table(model):
    top = DOCUMENTED_TOP_MICROSTEPS[model]
    for n in (1, 2, 4, 8, 16, 32, 64, 128, 256):
        if n <= top:
            assert T.MICROSTEPS_BY_CODE[T.step_mode_code(model, n)] == n
        else:
            with pytest.raises(ValueError, match=f"{model} supports full to 1/{top} stepping only"):
                T.step_mode_code(model, n)
    # The simulated Tic ignores a code its model lacks (a raw request past the driver) and clamps the
    # current to the model's top; the read-back tells.
    b = FakeUsbBackend()
    b.add(TicFirmware(model), "1")
    tr = open_tic(backend=b)
    tic = Tic(tr)
    tic.set_step_mode(4)
    for n in (64, 128, 256):
        tr.control_out(Command.SET_STEP_MODE, T.STEP_MODE_CODES[n], 0)
    assert tic.status().microsteps == (256 if top == 256 else 4)  # the lacking codes changed nothing
    tr.control_out(Command.SET_CURRENT_LIMIT, 127, 0)
    assert T.current_ma(model, tic.status().current_limit_code) <= T.MAX_CURRENT_MA[model]
    if model == "T500":
        assert tic.set_current_limit(500) == 495 and tic.status().current_limit_code == 4
    else:
        unit = DOCUMENTED_MA_PER_CODE[model]
        code = T.current_code(model, 1000)
        assert code == int(1000 // unit)
        tic.set_current_limit(1000)
        assert tic.status().current_limit_code == code
        assert abs(T.current_ma(model, code) - code * unit) < 0.5
    with pytest.raises(ValueError, match=f"{model} takes at most"):
        T.current_code(model, T.MAX_CURRENT_MA[model] + 1)


def test_t500_rules():
    assert T.step_mode_code("T500", 8) == 3
    with pytest.raises(ValueError, match="T500 supports full to 1/8"):
        T.step_mode_code("T500", 16)
    assert T.step_mode_code("36v4", 64) == 7
    assert [T.current_code("T500", ma) for ma in (0, 100, 174, 343, 500, 3093)] == [0, 1, 2, 3, 4, 32]
    assert T.current_ma("T500", 3) == 343
    assert T.current_code("T834", 343) == 10 and T.current_code("T249", 343) == 8
    assert T.current_ma("36v4", 10) == 716  # about 71.6 mA a code, not 32
    # The simulated T500 holds to them even when a raw request breaks the rule.
    b = FakeUsbBackend()
    b.add(TicFirmware("T500"), "1")
    tr = open_tic(backend=b)
    tic = Tic(tr)
    tic.set_step_mode(4)
    tr.control_out(Command.SET_STEP_MODE, 5, 0)
    tr.control_out(Command.SET_CURRENT_LIMIT, 90, 0)
    st = tic.status()
    assert st.step_mode == 2 and st.current_limit_code == 32
    assert tic.set_current_limit(500) == 495


# ------------------------------------------------------------------ simulated device


def make_tic(clock=None, serial="00200001", product="T500", **axis):
    clock = clock or SimClock()
    b = FakeUsbBackend()
    fw = TicFirmware(product, clock, Axis(**axis))
    dev = b.add(fw, serial)
    tic = Tic(open_tic(serial, backend=b), clock=clock, sleep=clock.sleep)
    tic.set_max_speed(2000 * 10000)
    tic.set_max_accel(4000 * 100)
    return tic, fw, dev, clock, b


def test_start_up_needs_energize_and_exit_safe_start():
    tic, fw, *_ = make_tic()
    assert tic.status().operation_state is OperationState.DEENERGIZED
    tic.energize()
    st = tic.status()
    assert st.operation_state is OperationState.SOFT_ERROR and TicErrorBits.SAFE_START_VIOLATION in st.errors
    with pytest.raises(T.TicFaultError, match="safe start violation"):
        tic.move_to(100, 5)
    assert tic.start().operation_state is OperationState.NORMAL


def test_trapezoidal_move_timing_and_keep_alive():
    tic, fw, dev, clock, _ = make_tic()
    tic.start()
    t0 = clock()
    st = tic.move_to(10_000, timeout_s=30)
    took = clock() - t0
    # 2000 steps/s, 4000 steps/s^2: 0.5 s up, 0.5 s down, 4 s cruising = 5.5 s (+ poll granularity).
    assert st.current_position == 10_000 and fw.axis.physical == pytest.approx(10_000)
    assert 5.45 <= took <= 5.6
    assert not st.errors & TicErrorBits.COMMAND_TIMEOUT  # the 1 s command timeout was kept alive


def test_starting_speed_shortens_the_ramp():
    tic, fw, dev, clock, _ = make_tic()
    tic.set_starting_speed(1000 * 10000)
    tic.start()
    t0 = clock()
    tic.move_to(10_000, 30)
    assert clock() - t0 == pytest.approx(5.25, abs=0.08)  # ramps only from 1000 to 2000 steps/s


def test_command_timeout_stops_an_unsupervised_motor():
    tic, fw, dev, clock, _ = make_tic()
    tic.start()
    tic.set_target_position(100_000)
    clock.sleep(1.5)  # nobody resets the command timeout
    st = tic.status()
    assert TicErrorBits.COMMAND_TIMEOUT in st.errors and st.operation_state is OperationState.SOFT_ERROR
    clock.sleep(2.0)
    assert tic.status().current_velocity == 0
    with pytest.raises(T.TicFaultError, match="command timeout"):
        tic._check(tic.status(), "move")


def test_homing_finds_the_switch_backs_off_and_zeroes():
    tic, fw, dev, clock, _ = make_tic(reverse_switch=-50.0, physical=3000.0)
    tic.start()
    st = tic.home(forward=False, timeout_s=120)
    assert st.current_position == 0 and not st.position_uncertain and not st.homing_active
    assert not st.reverse_limit_active
    assert fw.axis.physical == pytest.approx(-50.0, abs=1.0)  # zero sits at the switch
    assert tic.move_to(400, 10).current_position == 400


def test_homing_without_a_switch_fails_in_bounded_time():
    tic, fw, dev, clock, _ = make_tic()  # no switch wired: the Tic would run forever
    tic.start()
    t0 = clock()
    with pytest.raises(T.TicMotionTimeoutError, match="homing reverse found no limit switch within 30 s"):
        tic.home(forward=False, timeout_s=30)
    assert 30 <= clock() - t0 <= 30.2
    assert not tic.status().homing_active  # stopped, not left running


def test_a_switch_that_never_triggers_is_caught_too():
    tic, fw, dev, clock, _ = make_tic(forward_switch=500.0, switch_broken=True)
    tic.start()
    with pytest.raises(T.TicMotionTimeoutError):
        tic.home(forward=True, timeout_s=20)


def test_limit_switch_hit_mid_move_stops_with_clear_error():
    tic, fw, dev, clock, _ = make_tic(forward_switch=2000.0)
    tic.start()
    with pytest.raises(T.TicLimitError, match="forward limit switch active"):
        tic.move_to(5000, 20)
    assert fw.axis.physical == pytest.approx(2000, abs=10)
    assert tic.move_to(1000, 10).current_position == 1000  # backing off the switch is allowed


def test_reset_clears_position_and_reenters_safe_start():
    tic, fw, *_ = make_tic()
    tic.start()
    tic.move_to(300, 5)
    tic.reset()
    st = tic.status()
    assert st.current_position == 0 and st.operation_state is OperationState.DEENERGIZED
    tic.energize()
    assert TicErrorBits.SAFE_START_VIOLATION in tic.status().errors


def test_settings_write_read_and_reinitialize():
    tic, fw, *_ = make_tic()
    assert tic.command_timeout_ms() == 1000
    tic.set_setting(T.Setting.COMMAND_TIMEOUT, struct.pack("<H", 250))
    assert tic.command_timeout_ms() == 1000  # EEPROM written, not yet applied
    tic.reinitialize()
    assert tic.command_timeout_ms() == 250


# ------------------------------------------------------------------ USB failures


def test_unplug_mid_move_is_a_clear_error():
    tic, fw, dev, clock, _ = make_tic(serial="00200777")
    tic.start()
    dev.unplug_after_transfers = 20
    with pytest.raises(T.TicUnpluggedError, match=r"Tic T500 #00200777: device unplugged.*reconnect"):
        tic.move_to(50_000, 60)


def test_timeout_and_stall_are_named():
    tic, fw, dev, clock, _ = make_tic(serial="00200888")
    dev.timeout_next = 1
    with pytest.raises(T.TicTimeoutError, match="#00200888: USB request timed out"):
        tic.status()
    dev.stall_next = 1
    with pytest.raises(T.TicStallError, match="stalled the request"):
        tic.energize()
    with pytest.raises(T.TicStallError):
        tic.transport.control_out(0x55, 0, 0)  # a request the Tic does not know
    assert tic.status().operation_state is OperationState.DEENERGIZED  # the device still answers


def test_permission_denied_names_the_udev_rule():
    b = FakeUsbBackend()
    dev = b.add(TicFirmware("T500"), "00300001")
    dev.permission = False
    (info,) = list_tics(backend=b)
    assert info.serial_number is None and 'ATTRS{idVendor}=="1ffb"' in info.problem
    with pytest.raises(T.TicPermissionError, match=r"permission denied; install the udev rule"):
        open_tic("00300001", backend=b)


def test_selection_by_serial_among_several():
    b = FakeUsbBackend()
    for s in ("00000001", "00000002", "00000003"):
        b.add(TicFirmware("T500"), s)
    assert open_tic("00000002", backend=b).serial_number == "00000002"
    assert [i.serial_number for i in list_tics(backend=b)] == ["00000001", "00000002", "00000003"]
    with pytest.raises(T.TicNotFoundError, match="3 Tics connected"):
        open_tic(backend=b)
    with pytest.raises(T.TicNotFoundError, match="#00000009: not connected"):
        open_tic("00000009", backend=b)


def test_missing_libusb_is_a_clear_error(monkeypatch):
    def no_backend(*a, **k):
        raise usb.core.NoBackendError("No backend available")

    monkeypatch.setattr(usb.core, "find", no_backend)
    with pytest.raises(T.LibUsbMissingError, match="libusb is not installed"):
        list_tics()


# ------------------------------------------------------------------ documented semantics (the simulator as an oracle)


def test_position_uncertain_rules_and_the_counter_across_deenergize_errors_reset_and_power_cycle():
    tic, fw, dev, clock, _ = make_tic()
    assert tic.status().position_uncertain  # power-up
    tic.start()
    tic.halt_and_set_position(1234)
    assert not tic.status().position_uncertain  # only Halt and Set Position (or homing) clears it
    tic.deenergize()
    st = tic.status()
    assert st.position_uncertain and st.current_position == 1234  # de-energize: flag set, counter kept
    tic.start()
    tic.halt_and_set_position(1234)
    clock.sleep(1.5)  # no keep-alive for longer than the 1 s command timeout
    st = tic.status()
    assert st.errors & TicErrorBits.COMMAND_TIMEOUT and st.position_uncertain and st.current_position == 1234
    tic.start()
    tic.halt_and_set_position(1234)
    tic.halt_and_hold()
    assert tic.status().position_uncertain
    up = tic.status().uptime_ms
    tic.reinitialize()  # the USB Reset: counter cleared, the microcontroller keeps running
    st = tic.status()
    assert st.current_position == 0 and st.position_uncertain and st.uptime_ms >= up
    tic.start()
    tic.halt_and_set_position(-777)
    clock.sleep(5.0)
    fw.power_cycle()
    st = tic.status()
    assert st.current_position == 0 and st.position_uncertain and st.uptime_ms < 100 and st.reset_cause == 0
    assert st.operation_state is not OperationState.NORMAL  # safe start again after power-up


def test_a_wrong_running_step_mode_moves_the_mechanics_by_its_own_step_size():
    # The mechanics are counted in 1/8 steps; a Tic left at full steps travels 8x per counted step.
    tic, fw, dev, clock, _ = make_tic(microsteps_ref=8)
    tic.start()
    tic.halt_and_set_position(0)
    tic.set_max_speed(2_000_000)
    tic.move_to(100, 30.0)
    assert fw.axis.physical == pytest.approx(800)
    tic.set_step_mode(8)
    tic.move_to(200, 30.0)
    assert fw.axis.physical == pytest.approx(900)


def test_lost_steps_leave_the_counter_ahead_of_the_mechanics():
    tic, fw, dev, clock, _ = make_tic(slip=0.02)
    tic.start()
    tic.halt_and_set_position(0)
    tic.move_to(5000, 120.0)
    assert tic.status().current_position == 5000  # the Tic cannot see a stall
    assert fw.axis.physical == pytest.approx(4900)


def test_a_bouncing_switch_still_homes_within_its_bounce_band():
    positions = []
    for seed in range(3):
        tic, fw, dev, clock, _ = make_tic(reverse_switch=0.0, physical=2000.0, bounce=30.0, bounce_seed=seed)
        tic.start()
        tic.home(False, 120.0)
        assert not tic.status().position_uncertain
        positions.append(fw.axis.physical)
    assert all(-1.0 <= p <= 31.0 for p in positions), positions  # the chatter starts 30 steps before the switch
    assert max(positions) - min(positions) > 0.5  # it chatters: where it homes varies from run to run


def test_state_survives_a_snapshot_into_another_process():
    tic, fw, dev, clock, _ = make_tic(reverse_switch=0.0, physical=500.0)
    tic.start()
    tic.halt_and_set_position(42)
    tic.set_step_mode(4)
    tic.deenergize()
    snap = fw.snapshot()
    clock2 = SimClock(clock())
    fw2 = TicFirmware.restore(snap, clock2)
    assert fw2.snapshot() == snap
    assert fw2.status().current_position == 42 and fw2.step_mode == 2 and fw2.axis.physical == 500.0


def test_a_realtime_clock_runs_with_the_wall_clock_after_a_jump(monkeypatch):
    """A driver's wait jumps a realtime clock ahead; afterwards it keeps running with the wall
    clock (a real Tic's uptime never stands still), so uptime minus wall time never shrinks."""
    wall = [100.0]
    monkeypatch.setattr("scant_core.hardware.sim_firmware.time.monotonic", lambda: wall[0])
    clock = SimClock(10.0, realtime=True)
    wall[0] += 1.0
    assert clock() == pytest.approx(11.0)
    clock.sleep(5.0)
    assert clock() == pytest.approx(16.0)
    wall[0] += 3.0  # the host busy for 3 s after the wait: the Tic aged by as much
    assert clock() == pytest.approx(19.0)
    virtual = SimClock(10.0)
    wall[0] += 3.0
    assert virtual() == 10.0  # without realtime, time passes only in sleeps
