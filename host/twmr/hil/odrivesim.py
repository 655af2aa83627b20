"""A simulated ODrive axis on CANSimple: what the HIL rig puts on the bus in place of each wheel's motor driver.

One ``SimulatedAxis`` per wheel, driven by the HIL loop's clock (seconds of
simulated time, no wall clock):

* **axis state machine**: IDLE at boot; Set_Axis_State CLOSED_LOOP_CONTROL
  enters closed loop only without an active error (as ODrive refuses to arm
  with one); Set_Axis_State IDLE disarms;
* **controller mode**: Set_Controller_Mode; torque is applied only in
  TORQUE_CONTROL with PASSTHROUGH input and in closed loop;
* **torque**: Set_Input_Torque (float32 N*m at the motor), limited to the
  motor torque limit (``[odrive] motor_torque_limit_nm``, ODrive's
  ``torque_lim``);
* **cyclic messages**: Get_Encoder_Estimates every ``encoder_msg_rate_ms``,
  Heartbeat every 100 ms (ODrive's defaults otherwise);
* **CAN watchdog**: every frame addressed to the node feeds it; in closed
  loop, no frame for ``watchdog_timeout`` drops the axis to IDLE with
  WATCHDOG_TIMER_EXPIRED in Axis_Error (cleared by Clear_Errors).

The encoder estimates come from the plant's wheel angle and speed relative
to the chassis through the gear ratio and direction, rounded to float32 as
the ODrive's own float32 estimator holds them.

``OdriveRig`` is what the one HIL loop (``twmr.hil.loop.HilLoop``) puts on
the bus in place of the robot on the ``odrive`` bus profile, chosen once from
the design's ``[bus]``: the two axes and the raw IMU model
(``twmr.sim.imu.ImuModel``, seeded) whose samples go out as IMU Sample
injection frames (``twmr.wire.imuframe``). Per period it yields the axes'
cyclic frames due and one IMU Sample (last: it starts the firmware's step);
the firmware's CANSimple commands go to the axes, and the plant gets the
torque the axes apply (``wheel_torques_nm``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from twmr.control.designfile import BusConfig, DesignFile
from twmr.sim.disturbances import Disturbance
from twmr.sim.imu import CALIBRATED_ACCEL_OFFSET_MG, ImuModel
from twmr.sim.plant import Params
from twmr.sim.sensors import ENC_LSB_RAD, SPEED_LSB_RADPS, RawInput
from twmr.wire import e2e as e2e
from twmr.wire import imuframe as imuframe
from twmr.wire import odrive as odrive
from twmr.wire import periods as periods
from twmr.wire.odrive import AxisError, AxisState, ControlMode, InputMode
from twmr.wire.transport import Frame


@dataclass
class SimulatedAxis:
    """One ODrive axis (node) on the bus; ``side`` is ``"left"`` or ``"right"`` (direction from the design)."""

    bus: BusConfig
    side: str
    axis_state: int = AxisState.IDLE
    axis_error: int = 0
    control_mode: int = ControlMode.VOLTAGE_CONTROL
    input_mode: int = InputMode.INACTIVE
    input_torque_nm: float = 0.0
    last_feed_s: float = 0.0
    next_heartbeat_s: float = 0.0
    next_encoder_s: float = 0.0
    pos_turns: float = 0.0
    vel_turns_s: float = 0.0
    counts: dict[str, int] = field(default_factory=lambda: {"rx": 0, "ignored": 0, "watchdog_trips": 0})

    def __post_init__(self) -> None:
        if self.side not in ("left", "right"):
            raise ValueError(f"side must be left or right, got {self.side!r}")

    @property
    def node_id(self) -> int:
        """This axis' CANSimple node ID."""
        return self.bus.left_node_id if self.side == "left" else self.bus.right_node_id

    @property
    def direction(self) -> int:
        """+1 or -1: wheel forward -> motor positive."""
        return self.bus.direction_left if self.side == "left" else self.bus.direction_right

    # ------------------------------------------------------------------------- bus input ----
    def on_frame(self, arbitration_id: int, data: bytes, t_s: float) -> bool:
        """Handle a frame from the bus at time ``t_s``; returns whether it was addressed to this node."""
        node, cmd = odrive.split_id(arbitration_id)
        if node != self.node_id:
            return False
        self.counts["rx"] += 1
        self.last_feed_s = t_s  # every frame to the node feeds its watchdog
        if cmd == odrive.SET_AXIS_STATE and len(data) >= 4:
            req = int.from_bytes(data[:4], "little")
            if req == AxisState.IDLE:
                self.axis_state = AxisState.IDLE
            elif req == AxisState.CLOSED_LOOP_CONTROL and self.axis_error == 0:
                self.axis_state = AxisState.CLOSED_LOOP_CONTROL
        elif cmd == odrive.SET_CONTROLLER_MODE and len(data) == 8:
            self.control_mode, self.input_mode = (int.from_bytes(data[i : i + 4], "little") for i in (0, 4))
        elif cmd == odrive.SET_INPUT_TORQUE and len(data) == 8:
            self.input_torque_nm = odrive.bits_f32(odrive.decode_set_input_torque(data))
        elif cmd == odrive.CLEAR_ERRORS:
            self.axis_error = 0
        else:
            self.counts["ignored"] += 1
        return True

    # ------------------------------------------------------------------------ time step ----
    def set_wheel(self, angle_rad: float, speed_radps: float) -> None:
        """The wheel's angle and speed relative to the chassis (the plant's), seen as motor turns and turns/s."""
        k = self.direction * self.bus.gear_ratio / (2.0 * math.pi)
        self.pos_turns = k * angle_rad
        self.vel_turns_s = k * speed_radps

    def poll(self, t_s: float) -> list[tuple[int, bytes]]:
        """Advance to ``t_s``: run the watchdog, return the cyclic frames now due (encoder estimates, heartbeat)."""
        if (
            self.axis_state == AxisState.CLOSED_LOOP_CONTROL
            and t_s - self.last_feed_s > self.bus.watchdog_timeout_s + 1e-12
        ):
            self.axis_state = AxisState.IDLE
            self.axis_error |= AxisError.WATCHDOG_TIMER_EXPIRED
            self.counts["watchdog_trips"] += 1
        out: list[tuple[int, bytes]] = []
        if t_s + 1e-12 >= self.next_encoder_s:
            data = odrive.encode_encoder_estimates(odrive.f32_bits(self.pos_turns), odrive.f32_bits(self.vel_turns_s))
            out.append((odrive.frame_id(self.node_id, odrive.GET_ENCODER_ESTIMATES), data))
            self.next_encoder_s += round(self.bus.encoder_period_ms) * 1e-3
        if t_s + 1e-12 >= self.next_heartbeat_s:
            data = odrive.encode_heartbeat(self.axis_error, self.axis_state)
            out.append((odrive.frame_id(self.node_id, odrive.HEARTBEAT), data))
            self.next_heartbeat_s += periods.ODRIVE_HEARTBEAT_PERIOD_S
        return out

    # --------------------------------------------------------------------------- output ----
    @property
    def motor_torque_nm(self) -> float:
        """Torque at the motor shaft: the input, limited, in closed-loop torque passthrough; else 0."""
        if (
            self.axis_state != AxisState.CLOSED_LOOP_CONTROL
            or self.control_mode != ControlMode.TORQUE_CONTROL
            or self.input_mode != InputMode.PASSTHROUGH
            or not math.isfinite(self.input_torque_nm)
        ):
            return 0.0
        lim = self.bus.motor_torque_limit_nm
        return max(-lim, min(lim, self.input_torque_nm))

    @property
    def wheel_torque_nm(self) -> float:
        """The torque this axis puts on its wheel (the plant's input C_L or C_R)."""
        return self.direction * self.bus.gear_ratio * self.motor_torque_nm


class OdriveRig:
    """The ODrive profile's simulated nodes in the one HIL loop: two axes and the raw IMU (module docstring).

    Parameters
    ----------
    df : the design (its ``[bus]``/``[odrive]`` tables; the estimator's IMU mounting height).
    params : the simulated plant's parameters (the IMU's g and the plant derivative).
    seed : the IMU model's seed.
    start_s : simulated time of the first period (negative for a pre-roll before t = 0).
    """

    def __init__(self, df: DesignFile, params: Params, *, seed: int = 0, start_s: float = 0.0) -> None:
        from twmr.control import estimator as est  # the design of the estimator says where the IMU sits

        self.bus = df.bus
        self.axes = (SimulatedAxis(df.bus, "left"), SimulatedAxis(df.bus, "right"))
        for ax in self.axes:
            ax.next_encoder_s = ax.next_heartbeat_s = ax.last_feed_s = start_s
        self.imu = ImuModel(params, df.ts_s, seed, mount_height_m=est.design(df).h_m,
                            accel_offset_mg=CALIBRATED_ACCEL_OFFSET_MG)  # fmt: skip
        self.imu_counter = 0
        #: The firmware's frames the axes take (the host listens to these).
        self.command_ids = tuple(odrive.frame_id(n, c) for n in (df.bus.left_node_id, df.bus.right_node_id)
                                 for c in (odrive.SET_AXIS_STATE, odrive.SET_CONTROLLER_MODE,
                                           odrive.SET_INPUT_TORQUE, odrive.CLEAR_ERRORS))  # fmt: skip
        self._by_id = {fid: self.axes[i // 4] for i, fid in enumerate(self.command_ids)}
        self.nodes = (df.bus.left_node_id, df.bus.right_node_id)

    def frames(self, t_s: float, x: tuple[float, ...], raw: RawInput, u_held: tuple[float, float],
               dist: Disturbance | None) -> list[tuple[int, bytes]]:  # fmt: skip
        """The period at ``t_s``: each axis' cyclic frames due, then the IMU Sample of state ``x``.

        The wheels' angle and speed relative to the chassis are the sensor model's (``raw``: 4096 counts
        per wheel turn, 2^-9 rad/s), so both profiles see the same quantised wheels. ``dist`` None: the
        robot is held still at ``x`` (the pre-roll before the release: no acceleration).
        """
        out: list[tuple[int, bytes]] = []
        left, right = self.axes
        left.set_wheel(raw.enc_left_raw * ENC_LSB_RAD, raw.speed_left_raw * SPEED_LSB_RADPS)
        right.set_wheel(raw.enc_right_raw * ENC_LSB_RAD, raw.speed_right_raw * SPEED_LSB_RADPS)
        out += left.poll(t_s)
        out += right.poll(t_s)
        s = self.imu.sample(x, np.zeros(6)) if dist is None else self.imu.sample_in_loop(x, u_held, dist, t_s)
        c = self.imu_counter
        self.imu_counter = e2e.next_counter(c)
        out.append((imuframe.IMU_SAMPLE_ID, imuframe.encode(c, s.gyro_y, s.gyro_z, s.acc_x)))
        return out

    def reaches_core(self, f: Frame) -> bool:
        """The firmware port's receive filter on this profile: the robot's ID block and both nodes' IDs."""
        return odrive.port_receives(f.arbitration_id, extended=f.extended, remote=f.remote, nodes=self.nodes)

    def on_command(self, fid: int, data: bytes, t_s: float) -> bool:
        """A firmware frame to an axis; False when ``fid`` is none of the axes' commands."""
        ax = self._by_id.get(fid)
        if ax is None:
            return False
        ax.on_frame(fid, data, t_s)
        return True

    def wheel_torques_nm(self) -> tuple[float, float]:
        """The torque each axis puts on its wheel now (C_L, C_R)."""
        return self.axes[0].wheel_torque_nm, self.axes[1].wheel_torque_nm

