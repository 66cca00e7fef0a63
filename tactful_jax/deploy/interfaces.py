"""The small interfaces the hardware loop drives: arm, hand, tactile array, taxel kinematics, clock.

A real deployment implements them over the vendors' drivers (UR RTDE for the arm, the hand's
serial protocol, the taxel array's frame stream, forward kinematics for taxel positions);
`tactful_jax.deploy.sim_robot.SimRobot` implements them over our simulated task for tests and
`tactful run`. Everything here is NumPy and the standard library.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Protocol

import numpy as np


class RobotStop(RuntimeError):
    """The loop stopped the robot; the message says why."""


class SensorError(RobotStop):
    """A reading was stale, malformed or out of range: the loop does not act on it."""


class SafetyError(RobotStop):
    """A command would leave the safety limits (workspace box, speed, force): it is refused."""


@dataclasses.dataclass(frozen=True)
class ArmState:
    joints: np.ndarray  # [6] rad
    tcp_pos: np.ndarray  # [3] m, tool-centre point = end-effector (palm) centre, robot base frame
    flange_quat: np.ndarray  # [4] (w, x, y, z), flange orientation in the base frame
    stamp: float  # s, clock time of the reading


@dataclasses.dataclass(frozen=True)
class HandState:
    joints: np.ndarray  # [6] rad, the actuated joints (thumb rotation, thumb, index .. little)
    targets: np.ndarray  # [6] rad, the current joint targets
    stamp: float


@dataclasses.dataclass(frozen=True)
class TactileFrame:
    counts: np.ndarray  # [1062] raw 12-bit readings in the vendor's order
    stamp: float


class Arm(Protocol):
    def read(self) -> ArmState: ...
    def command_delta(self, translation_m: np.ndarray, rotation_vec_rad: np.ndarray) -> None: ...
    def stop(self) -> None: ...


class Hand(Protocol):
    def read(self) -> HandState: ...
    def command(self, targets_rad: np.ndarray) -> None: ...
    def stop(self) -> None: ...


class TactileArray(Protocol):
    def read(self) -> TactileFrame: ...


class TaxelKinematics(Protocol):
    def taxel_positions(self, arm: ArmState, hand: HandState) -> np.ndarray:
        """[1062, 3] world taxel positions for the given readings (forward kinematics)."""
        ...


class Clock(Protocol):
    def now(self) -> float: ...
    def sleep_until(self, t: float) -> None: ...


class WallClock:
    """Real time (monotonic)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        dt = t - time.monotonic()
        if dt > 0:
            time.sleep(dt)
