"""The three-axis scanner on simulated Tics: units, homing, limits, one axis at a time, safe exits."""

import pytest

from scant_core.config import ScanConfig
from scant_core.hardware.scanner import NotHomedError, ScannerError, ScannerLimitError
from scant_core.hardware.simulated import SimulatedScannerRig
from scant_core.hardware.tic import TicErrorBits, TicUnpluggedError


@pytest.fixture
def rig():
    return SimulatedScannerRig(ScanConfig().hardware, start=(12.0, 0.0, -31.0))


def energized(rig):
    return [rig.firmware(a).energized for a in "xyz"]


def test_homes_x_and_z_to_their_switches(rig):
    with rig.scanner() as sc:
        sc.home()
        pos = sc.position()
        assert (pos.x, pos.z) == pytest.approx((-42.75, 0.0))
        true = rig.true_position()
        assert true[0] == pytest.approx(-42.75, abs=0.01) and true[2] == pytest.approx(0.0, abs=0.01)


def test_moves_in_physical_units(rig):
    with rig.scanner() as sc:
        sc.home()
        pos = sc.move(x=11.25, y=-90.0, z=-50.0)
        assert (pos.x, pos.y, pos.z) == pytest.approx((11.25, -90.0, -50.0))
        true = rig.true_position()
        assert true == pytest.approx((11.25, -90.0, -50.0), abs=0.01)
        # 0.225 deg per microstep on X: a target between steps lands on the nearest one.
        assert sc.move(x=30.0).x == pytest.approx(29.925)


def test_target_outside_soft_limits_is_refused_before_anything_moves(rig):
    with rig.scanner() as sc:
        sc.home()
        sc.move(x=0.0, z=-40.0)
        before = rig.true_position()
        with pytest.raises(ScannerLimitError, match=r"axis Z .*target 5 mm is outside the soft limits "
                                                    r"\[-112.5, 0\] mm; nothing moved"):
            sc.move(x=20.0, z=5.0)  # X is fine, but nothing moves when any target is bad
        assert rig.true_position() == before


def test_unhomed_axes_refuse_to_move(rig):
    with rig.scanner() as sc:
        with pytest.raises(NotHomedError, match="axis X .* not homed; run 'scant home' first"):
            sc.move(x=0.0)
        assert sc.move(y=45.0).y == pytest.approx(45.0)  # Y has no switch: zero is where it started


def test_axes_move_one_at_a_time(rig):
    with rig.scanner() as sc:
        sc.home()
        sc.move(x=20.0, y=180.0, z=-60.0)
        sc.move(x=-20.0, y=360.0, z=-40.0)
    spans = {a: rig.firmware(a).motion for a in "xyz"}
    assert all(spans[a] for a in "xyz")
    flat = sorted((s, e, a) for a, ivs in spans.items() for s, e in ivs)
    for (s1, e1, a1), (s2, e2, a2) in zip(flat, flat[1:]):
        assert e1 is not None and e1 <= s2 + 1e-9, f"{a1} and {a2} moved at the same time"


def test_motors_are_deenergized_on_exit_exception_and_fault(rig):
    with rig.scanner() as sc:
        sc.home()
    assert energized(rig) == [False, False, False]
    with pytest.raises(RuntimeError, match="boom"):
        with rig.scanner() as sc:
            assert energized(rig) == [True, True, True]
            raise RuntimeError("boom")
    assert energized(rig) == [False, False, False]
    sc = rig.scanner()
    sc.start()
    sc.home(("z",))
    rig.devices["z"].unplug_after_transfers = 10
    with pytest.raises(TicUnpluggedError):
        sc.move(z=-80.0)
    assert energized(rig) == [False, False, False]  # a fault on one axis stops them all


def test_idle_axes_are_kept_alive_during_long_moves(rig):
    with rig.scanner() as sc:
        sc.home()  # tens of seconds of homing while Y stands still
        sc.wait(3.0)
        assert sc.move(y=45.0).y == pytest.approx(45.0)
    for axis in "xyz":
        assert not rig.firmware(axis).errors_occurred & TicErrorBits.COMMAND_TIMEOUT, axis


def test_missing_serial_number_is_a_clear_error():
    with pytest.raises(ScannerError, match="hardware.x.serial_number is not set"):
        from scant_core.hardware.scanner import Scanner

        Scanner.open(ScanConfig().hardware)


def _stored(fw, **values):
    """Write stored (EEPROM) settings into a simulated Tic, as another program could have left them."""
    import struct

    from scant_core.hardware.tic import Setting

    for name, value in values.items():
        offset = Setting[name.upper()]
        if name in ("step_mode", "current_limit"):
            fw.eeprom[offset] = value
        else:
            struct.pack_into("<I", fw.eeprom, offset, value)
    fw.settings = bytearray(fw.eeprom)
    fw._load_motion_settings()


def test_reinitialize_discards_temporary_settings_as_the_tic_does(rig):
    """The simulator's side of the contract (Pololu: Reinitialize reloads every setting from EEPROM
    and discards changes made with commands)."""
    with rig.scanner() as sc:
        tic, fw = sc.axes["x"].tic, rig.firmware("x")
        tic.set_step_mode(8)
        tic.set_max_speed(123_456)
        assert (tic.status().step_mode, tic.status().max_speed) == (3, 123_456)
        tic.reinitialize()
        st = tic.status()
        assert (st.step_mode, st.max_speed) == (fw.eeprom[0x41], int.from_bytes(fw.eeprom[0x47:0x4B], "little"))
        assert st.position_uncertain and st.current_position == 0


@pytest.mark.parametrize("stored_homing_speed", [1_000_000, None])  # differs from the config's / already equal
def test_configure_leaves_every_axis_with_the_configured_settings_over_a_different_eeprom(stored_homing_speed):
    """Full steps, a low current and other speeds stored: after start(), the variables block reads
    the configured step mode, current and speeds on every axis, whether or not the homing speeds
    had to be written (and Reinitialize called) first."""
    from scant_core.hardware.tic import current_code

    hw = ScanConfig().hardware
    rig = SimulatedScannerRig(hw)
    for axis in "xyz":
        fw = rig.firmware(axis)
        stored = {"step_mode": 0, "current_limit": 1, "max_speed": 77_000, "max_accel": 5_000, "max_decel": 900}
        if stored_homing_speed is None:  # already what configure() writes: no Reinitialize
            cal = getattr(rig.hardware, axis)
            stored["homing_speed_towards"] = stored["homing_speed_away"] = int(
                round(cal.max_speed / 4 * cal.microsteps_per_unit * 10000))
        _stored(fw, **stored)
    with rig.scanner() as sc:
        for name, ax in sc.axes.items():
            st, cal = ax.tic.status(), ax.cal
            assert st.microsteps == cal.microsteps, name
            assert st.current_limit_code == current_code("T500", cal.current_ma), name
            assert st.max_speed == ax.speed_code(cal.max_speed) and st.max_accel == ax.accel_code(cal.acceleration)
            assert st.max_decel == 0 and st.starting_speed == 0
        sc.home()
        pos = sc.move(x=0.0, z=-20.0)
        assert rig.true_position()[0] == pytest.approx(pos.x, abs=0.01)
        assert rig.true_position()[2] == pytest.approx(pos.z, abs=0.01)


def test_a_setting_the_tic_does_not_take_is_a_clear_error(rig):
    """A Tic that ignores a command (another model, a firmware that clamps) is caught by the read-back."""
    fw = rig.firmware("z")
    original = fw.control_out

    def ignore_max_speed(request, value, index):
        from scant_core.hardware.tic import Command

        if request == Command.SET_MAX_SPEED:
            return True
        return original(request, value, index)

    fw.control_out = ignore_max_speed
    with pytest.raises(ScannerError, match=r"axis Z .*reads back max speed .*\(set \d+\).*hardware\.z"):
        rig.scanner().start()


# ------------------------------------------------------------------ state across program runs


def _scant(*args, check=True):
    import subprocess
    import sys
    from pathlib import Path

    scant = Path(sys.executable).with_name("scant")
    done = subprocess.run([str(scant), *args], capture_output=True, text=True, timeout=300)
    if check:
        assert done.returncode == 0, done.stderr
    return done


def test_commands_in_separate_processes_act_on_one_machine():
    import json

    _scant("home", "--simulate")
    _scant("move", "--y", "90", "--simulate")
    _scant("move", "--y", "90", "--simulate")  # the same angle again: no turn, not 180 deg
    status = json.loads(_scant("status", "--simulate", "--json").stdout)
    axes = status["axes"]
    assert axes["y"]["position"] == pytest.approx(90.0) and axes["y"]["homed"]
    assert axes["x"]["homed"] and axes["z"]["homed"]
    assert all(not axes[a]["energized"] for a in "xyz")  # every command de-energizes on exit
    for a in "xyz":
        assert axes[a]["step_mode_read"] == axes[a]["step_mode_config"]
        assert axes[a]["current_ma_read"] == axes[a]["current_ma_config"]
    # And the simulated mechanics agree with what the Tics count.
    from scant_core.hardware.simulated import SimulatedScannerRig

    true = SimulatedScannerRig.persistent(ScanConfig().hardware).true_position()
    assert true == pytest.approx((-42.75, 90.0, 0.0), abs=0.01)
    _scant("move", "--x", "10", "--z", "-20", "--simulate")  # homed X and Z move without homing again
    assert SimulatedScannerRig.persistent(ScanConfig().hardware).true_position() == pytest.approx(
        (10.0, 90.0, -20.0), abs=0.25)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_a_tic_power_cycled_between_commands_is_refused_by_name(axis):
    from scant_core.hardware.simulated import SimulatedScannerRig

    _scant("home", "--simulate")
    _scant("move", "--y", "45", "--simulate")
    SimulatedScannerRig.persistent(ScanConfig().hardware).power_cycle(axis)
    done = _scant("move", f"--{axis}", "10", "--simulate", check=False)
    assert done.returncode == 3
    assert f"axis {axis.upper()} (Tic T500" in done.stderr and "power-cycled" in done.stderr
    assert ("run 'scant home'" if axis == "x" else "scant home --y-zero-here") in done.stderr
    # The other axes are still trusted.
    other = "y" if axis == "x" else "x"
    assert _scant("move", f"--{other}", "20", "--simulate", check=False).returncode == 0
    if axis == "y":
        _scant("home", "--simulate", "--y-is", "45")  # the user says where Y stands
        assert _scant("move", "--y", "10", "--simulate").returncode == 0


def test_a_tic_reset_by_another_program_is_noticed(rig):
    with rig.scanner() as sc:
        sc.home()
        sc.move(z=-30.0)
    rig.firmware("z").control_out(0xB0, 0, 0)  # Reset: the counter is cleared, the uptime goes on
    with rig.scanner() as sc:
        assert sc.axes["x"].homed and not sc.axes["z"].homed
        with pytest.raises(NotHomedError, match=r"axis Z .*position counter reads 0, -12000 was recorded"):
            sc.move(z=-40.0)


def test_a_move_cut_off_midway_is_still_trusted(rig):
    """A process killed mid-move: the counter is between the recorded start and target."""
    with rig.scanner() as sc:
        sc.home()
        steps = sc.check_target("y", 180.0)
        sc.record(moving="y", target=steps)
        sc.axes["y"].tic.set_target_position(steps)
        rig.clock.sleep(2.0)  # the motor is half-way when the program dies
        sc.axes["y"].tic.deenergize()
    with rig.scanner() as sc:
        assert sc.axes["y"].homed
        assert sc.move(y=180.0).y == pytest.approx(180.0)
    assert rig.true_position()[1] == pytest.approx(180.0, abs=0.01)
