"""The Tic's 85-byte variables block: :class:`TicStatus` decodes it (with properties for the
misc flags and the step mode), :func:`encode_variables` writes one (for the simulator)."""

from __future__ import annotations

import struct
from dataclasses import dataclass

from .tic_errors import TicError
from .tic_protocol import (
    MICROSTEPS_BY_CODE,
    VARIABLES_SIZE,
    MiscFlags,
    OperationState,
    PlanningMode,
    TicErrorBits,
)


_VARIABLES = struct.Struct("<BBHI x B i i I I I I i i i I B H I")  # 0x00 .. 0x38


@dataclass(frozen=True)
class TicStatus:
    operation_state: OperationState
    misc_flags: MiscFlags
    errors: TicErrorBits
    errors_occurred: int
    planning_mode: PlanningMode
    target_position: int
    target_velocity: int
    starting_speed: int
    max_speed: int
    max_decel: int
    max_accel: int
    current_position: int
    current_velocity: int
    acting_target_position: int
    time_since_last_step: int
    reset_cause: int
    vin_mv: int
    uptime_ms: int
    digital_readings: int
    step_mode: int
    current_limit_code: int
    decay_mode: int
    input_state: int

    @classmethod
    def decode(cls, block: bytes) -> "TicStatus":
        if len(block) < VARIABLES_SIZE:
            raise TicError(f"variables block is {len(block)} bytes, expected {VARIABLES_SIZE}")
        (state, flags, errors, occurred, planning, target_pos, target_vel, start_speed, max_speed, max_decel,
         max_accel, pos, vel, acting, since_step, reset_cause, vin, uptime) = _VARIABLES.unpack_from(block, 0)
        try:
            op = OperationState(state)
        except ValueError:
            op = OperationState.RESET
        return cls(
            op, MiscFlags(flags), TicErrorBits(errors & 0x1FF), occurred, PlanningMode(planning % 3), target_pos,
            target_vel, start_speed, max_speed, max_decel, max_accel, pos, vel, acting, since_step, reset_cause,
            vin, uptime, block[0x47], block[0x49], block[0x4A], block[0x4B], block[0x4C],
        )

    @property
    def energized(self) -> bool:
        return bool(self.misc_flags & MiscFlags.ENERGIZED)

    @property
    def position_uncertain(self) -> bool:
        return bool(self.misc_flags & MiscFlags.POSITION_UNCERTAIN)

    @property
    def forward_limit_active(self) -> bool:
        return bool(self.misc_flags & MiscFlags.FORWARD_LIMIT_ACTIVE)

    @property
    def reverse_limit_active(self) -> bool:
        return bool(self.misc_flags & MiscFlags.REVERSE_LIMIT_ACTIVE)

    @property
    def homing_active(self) -> bool:
        return bool(self.misc_flags & MiscFlags.HOMING_ACTIVE)

    @property
    def microsteps(self) -> int:
        return MICROSTEPS_BY_CODE.get(self.step_mode, 1)


def encode_variables(status: TicStatus) -> bytes:
    """The 85-byte block for a status (used by the simulator; inverse of decode)."""
    block = bytearray(VARIABLES_SIZE)
    _VARIABLES.pack_into(
        block, 0, int(status.operation_state), int(status.misc_flags), int(status.errors), status.errors_occurred,
        int(status.planning_mode), status.target_position, status.target_velocity, status.starting_speed,
        status.max_speed, status.max_decel, status.max_accel, status.current_position, status.current_velocity,
        status.acting_target_position, status.time_since_last_step, status.reset_cause, status.vin_mv,
        status.uptime_ms,
    )
    block[0x47] = status.digital_readings
    block[0x49], block[0x4A], block[0x4B], block[0x4C] = (status.step_mode, status.current_limit_code,
                                                          status.decay_mode, status.input_state)
    return bytes(block)
