"""A simulated robot behind the hardware interfaces, backed by our task environment.

`SimRobot(env, key)` runs one unbatched episode of a `BinSearchEnv`. Its `arm`, `hand`,
`tactile`, `kinematics` and `clock` implement the interfaces in `tactful_jax.deploy.interfaces`:
the arm reports joints, the tool-centre point (end-effector centre) and the flange orientation;
the hand its six actuated joints and targets; the tactile array the env's sensed 12-bit frame
(with the sensor model's noise, dead taxels and latency); the kinematics the taxels' world
positions. Commands are collected during a tick and the simulation advances one control step
when the loop sleeps until the next tick (`clock.sleep_until`), so the loop runs as fast as the
simulation and reads simulated time.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tactful_jax import sim
from tactful_jax.deploy.interfaces import ArmState, HandState, TactileFrame
from tactful_jax.envs.bin_search import TAXEL_OFFSET, BinSearchEnv
from tactful_jax.sim import hand as hand_lib
from tactful_jax.sim import taxels as tx
from tactful_jax.sim import ur10e


class SimRobot:
    def __init__(self, env: BinSearchEnv, key: jax.Array, period_s: float | None = None):
        """`period_s`: simulated seconds per tick (default: the env's control period; one control step a tick)."""
        self.env, self.period_s = env, env.config.scene.control_dt_s if period_s is None else period_s
        self._reset = jax.jit(env.reset)
        self._step = jax.jit(env.step)
        self._readings = jax.jit(self._readings_fn)
        self.state = self._reset(key)
        self.time = 0.0
        self._pending_arm = None
        self._pending_hand = None
        self.stopped = False
        self._cache = None
        cfg = env.config.scene
        self.action_scale = (cfg.max_translation_m, cfg.max_rotation_rad, cfg.max_hand_rad)
        self.arm, self.hand, self.tactile, self.kinematics, self.clock = (
            _Arm(self), _Hand(self), _Tactile(self), _Kinematics(self), _Clock(self))  # fmt: skip

    # ------------------------------------------------------------------ simulation
    def _readings_fn(self, state):
        ts = state.pipeline_state
        s = ts.sim
        names = list(hand_lib.HAND_JOINTS)
        qh = s.data.qpos[jnp.asarray(self.env.scene.hand_joint_qpos_adr)]
        act = qh[jnp.asarray([names.index(j) for j in hand_lib.ACTUATOR_JOINTS])]
        counts = jnp.round(ts.history[-1, TAXEL_OFFSET : TAXEL_OFFSET + hand_lib.NUM_TAXELS] * tx.FULL_SCALE_COUNTS)
        pos, _ = tx.taxel_frames(self.env.taxel_model, s.data)
        return dict(joints=s.arm_q, tcp=sim.ee_center(self.env.scene, s), quat=ur10e.flange_pose(s.arm_q)[1],
                    hand=act, targets=s.data.ctrl, counts=counts, taxels=pos)  # fmt: skip

    def readings(self) -> dict:
        if self._cache is None:
            self._cache = {k: np.asarray(v, np.float64) for k, v in self._readings(self.state).items()}
        return self._cache

    @property
    def done(self) -> bool:
        return bool(self.state.done > 0) or self.stopped

    @property
    def metrics(self) -> dict:
        return {k: float(v) for k, v in self.state.metrics.items()}

    def advance(self, t: float) -> None:
        """Apply the tick's commands as one control step (no command: hold), then set the time."""
        if not self.stopped and not self.done:
            r = self.readings()
            a = np.zeros(12, np.float32)
            if self._pending_arm is not None:
                a[:3] = self._pending_arm[0] / self.action_scale[0]
                a[3:6] = self._pending_arm[1] / self.action_scale[1]
            if self._pending_hand is not None:
                a[6:] = (self._pending_hand - r["targets"]) / self.action_scale[2]
            self.state = self._step(self.state, jnp.asarray(a))
            self._cache = None
        self._pending_arm = self._pending_hand = None
        self.time = max(self.time, t)


class _Arm:
    def __init__(self, robot: SimRobot):
        self.robot = robot

    def read(self) -> ArmState:
        r = self.robot.readings()
        return ArmState(joints=r["joints"], tcp_pos=r["tcp"], flange_quat=r["quat"], stamp=self.robot.time)

    def command_delta(self, translation_m, rotation_vec_rad) -> None:
        self.robot._pending_arm = (np.asarray(translation_m, np.float64), np.asarray(rotation_vec_rad, np.float64))

    def stop(self) -> None:
        self.robot.stopped = True
        self.robot._pending_arm = None


class _Hand:
    def __init__(self, robot: SimRobot):
        self.robot = robot

    def read(self) -> HandState:
        r = self.robot.readings()
        return HandState(joints=r["hand"], targets=r["targets"], stamp=self.robot.time)

    def command(self, targets_rad) -> None:
        self.robot._pending_hand = np.asarray(targets_rad, np.float64)

    def stop(self) -> None:
        self.robot.stopped = True
        self.robot._pending_hand = None


class _Tactile:
    def __init__(self, robot: SimRobot):
        self.robot = robot

    def read(self) -> TactileFrame:
        return TactileFrame(counts=self.robot.readings()["counts"].astype(np.uint16), stamp=self.robot.time)


class _Kinematics:
    def __init__(self, robot: SimRobot):
        self.robot = robot

    def taxel_positions(self, arm: ArmState, hand: HandState) -> np.ndarray:
        return self.robot.readings()["taxels"]


class _Clock:
    def __init__(self, robot: SimRobot):
        self.robot = robot

    def now(self) -> float:
        return self.robot.time

    def sleep_until(self, t: float) -> None:
        self.robot.advance(t)
