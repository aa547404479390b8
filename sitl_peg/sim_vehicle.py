"""One simulated vehicle without any I/O: physics, the PX4-like cascade, the commander and the battery, stepped
at the physics rate. The vehicle process (:mod:`sitl_peg.vehicle`) puts a MAVLink link around the same parts;
the in-process fleet (:mod:`sitl_peg.orchestrator.direct_fleet`) drives one of these per vehicle directly.

Sim time is an integer count of physics steps (``t_s = steps * dt_s``), so two vehicles advanced to the same
time are exactly there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sitl_peg.airframe import Airframe
from sitl_peg.autopilot.commander import BatteryModel, Commander, add_commander_params
from sitl_peg.autopilot.control import ControlCascade
from sitl_peg.autopilot.params import ParamTable
from sitl_peg.physics import QuadrotorPhysics

FloatArray = NDArray[np.float64]

PHYSICS_RATE_HZ = 250.0
PHYSICS_STEP_US = 4000  # 1 / PHYSICS_RATE_HZ in microseconds
MOTORS_OFF = (0.0, 0.0, 0.0, 0.0)


class SimVehicle:
    """Physics + autopilot of one vehicle. ``params`` are set at boot (PX4 names); a wrong name or value raises
    ValueError naming it."""

    def __init__(
        self,
        airframe: Airframe,
        *,
        system_id: int = 1,
        start_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        start_yaw_rad: float = 0.0,
        params: Mapping[str, float] | None = None,
    ) -> None:
        self.airframe = airframe
        self.dt_s = PHYSICS_STEP_US / 1e6
        self.params = ParamTable.for_airframe(airframe)
        add_commander_params(self.params)
        self.params.set("MAV_SYS_ID", system_id)
        for name, value in (params or {}).items():
            if name not in self.params:
                raise ValueError(f"parameter {name}: unknown parameter")
            try:
                self.params.set(name, value)
            except ValueError as exc:
                raise ValueError(f"parameter {name}={value}: {exc}") from exc
        start = np.array(start_ned_m, dtype=float)
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise ValueError(f"start_ned_m must be three finite numbers, got {start_ned_m!r}")
        start_ned = (float(start[0]), float(start[1]), float(start[2]))
        self.physics = QuadrotorPhysics(airframe, initial_position_ned_m=start_ned, ground_z_ned_m=start_ned[2])
        if start_yaw_rad:
            self.physics.reset(start_ned, start_yaw_rad)
        self.cascade = ControlCascade(airframe, self.params)
        battery = BatteryModel(
            cells=airframe.battery_cells,
            capacity_mah=airframe.battery_capacity_mah,
            cell_full_v=airframe.battery_cell_full_v,
            cell_empty_v=airframe.battery_cell_empty_v,
            idle_current_a=airframe.battery_idle_current_a,
            hover_current_a=airframe.battery_hover_current_a,
            hover_thrust_sum=4.0 * airframe.hover_thrust_normalised,
        )
        self.commander = Commander(self.params, battery, start)
        self.commander.last_yaw_rad = start_yaw_rad
        self.motors: Sequence[float] = MOTORS_OFF
        """The last step's four motor commands in [0, 1] (PX4 order)."""
        self._cascade_active = False
        self.steps = 0
        """Physics steps run since boot: sim time is ``steps`` x 4000 us."""
        #: fault injection (sitl_peg.faults.VehicleFaults): wind and motor efficiency applied every step when set
        self.faults: Any = None

    @property
    def t_s(self) -> float:
        return self.steps * self.dt_s

    @property
    def t_us(self) -> int:
        return self.steps * PHYSICS_STEP_US

    def step(self) -> None:
        """One physics period: commander -> cascade -> physics -> battery, on the physics' float tuples (no numpy
        in the per-step path)."""
        dt = self.dt_s
        phys = self.physics
        c = self.commander
        if self.faults is not None:
            phys.wind_ned_mps, phys.motor_efficiency = self.faults.physics_step(self.steps * dt, dt)
        p, v, q, w = phys.kinematics()
        sp = c.update(self.steps * dt, p, v, q, phys.landed, dt)
        if sp is None:
            self.motors = MOTORS_OFF
            self._cascade_active = False
        else:
            if not self._cascade_active:
                self.cascade.reset()
                self._cascade_active = True
            self.motors = self.cascade.update_floats(p, v, q, w, sp, dt, landed=not c.in_air)
        phys.step(self.motors, dt)
        c.battery.update(self.motors if sp is not None else None, c.armed, dt)
        self.steps += 1

    def run_until_us(self, t_us: int) -> None:
        """Step until sim time reaches ``t_us`` (rounded down to a whole step)."""
        target = t_us // PHYSICS_STEP_US
        while self.steps < target:
            self.step()


def steps_for(t_s: float) -> int:
    """The number of whole physics steps in ``t_s`` sim seconds (to the nearest step)."""
    return int(math.floor(t_s * PHYSICS_RATE_HZ + 0.5))
