"""The hardware loop: read, check, act at a fixed rate, stop on anything wrong.

The rate is the student's control rate (`control_dt_s` in its artefact: 20 Hz for the paper's
task): its actions are per-step changes of pose and hand targets and its frame offsets count
steps, so at another rate it would move at another speed and see another past; the loop refuses
one. The taxel array streams faster (50 Hz); each tick reads its newest frame.

Each tick: read the arm, the hand and the taxel frame; refuse stale or malformed readings
(`SensorError`) and excessive contact force (`SafetyError`); grow the student's tactile cloud;
run the NumPy student on its last frames; scale its actions; refuse a command that leaves the
workspace box or exceeds the per-tick speed limits (`SafetyError`); send it; sleep to the next
tick. On any `RobotStop` the arm and the hand are stopped before the error propagates, and the
loop's `report` says what happened. NumPy and the standard library only.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from tactful_jax.deploy.interfaces import (
    Arm,
    ArmState,
    Clock,
    Hand,
    HandState,
    RobotStop,
    SafetyError,
    SensorError,
    TactileArray,
    TaxelKinematics,
    WallClock,
)
from tactful_jax.deploy.student import FULL_SCALE_COUNTS, NUM_TAXELS, NumpyStudent


@dataclasses.dataclass(frozen=True)
class SafetyLimits:
    workspace_lower: tuple[float, float, float]
    workspace_upper: tuple[float, float, float]
    """Box the tool-centre point must stay in (commands whose target leaves it are refused)."""
    max_translation_m: float = 0.01
    """Largest tool translation per tick, per axis."""
    max_rotation_rad: float = 0.05
    """Largest rotation-vector component per tick."""
    max_hand_step_rad: float = 0.1
    """Largest change of a hand joint target per tick."""
    max_taxel_counts: int = 3900
    """A taxel above this (of 4095) means excessive contact force: stop."""
    stale_after_s: float = 0.05
    """A reading older than this (2.5 frames at 50 Hz) is stale: stop."""

    @staticmethod
    def from_student(student: NumpyStudent, **overrides) -> SafetyLimits:
        c = student.config
        s = c["action_scale"]
        base = dict(workspace_lower=tuple(c["workspace_lower"]), workspace_upper=tuple(c["workspace_upper"]),
                    max_translation_m=s[0], max_rotation_rad=s[1], max_hand_step_rad=s[2])  # fmt: skip
        return SafetyLimits(**{**base, **overrides})


@dataclasses.dataclass
class LoopReport:
    ticks: int = 0
    step_ms: list[float] = dataclasses.field(default_factory=list)
    """Wall-clock compute time per tick (read, check, features, student, command), ms."""
    overruns: int = 0
    """Ticks whose compute overran the period."""
    new_points: int = 0
    clipped_hand_targets: int = 0
    """Hand targets beyond the joint ranges, clipped to them (the env does the same)."""
    stopped: str | None = None
    """Why the loop stopped the robot (None: it ran to the end)."""


class ControlLoop:
    def __init__(self, student: NumpyStudent, arm: Arm, hand: Hand, tactile: TactileArray,
                 kinematics: TaxelKinematics, limits: SafetyLimits | None = None, rate_hz: float | None = None,
                 clock: Clock | None = None):  # fmt: skip
        trained_hz = 1.0 / float(student.config["control_dt_s"])
        rate_hz = trained_hz if rate_hz is None else rate_hz
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if abs(rate_hz - trained_hz) > 1e-6 * trained_hz:
            dt = student.config["control_dt_s"]
            raise ValueError(f"the student acts every {dt} s ({trained_hz:g} Hz, as trained): at {rate_hz:g} Hz its "
                             "per-step actions would move the robot at another speed")  # fmt: skip
        self.student, self.arm, self.hand, self.tactile, self.kinematics = student, arm, hand, tactile, kinematics
        self.limits = limits or SafetyLimits.from_student(student)
        self.period_s = 1.0 / rate_hz
        self.clock = clock or WallClock()
        self.cloud = student.new_cloud()
        self.history = student.new_history()
        self.memory = student.new_memory()  # a recurrent student's state over the episode (None: none)
        self.report = LoopReport()
        r = np.asarray(student.config["hand_target_ranges"], np.float64)
        self.hand_lower, self.hand_upper = r[:, 0], r[:, 1]

    # ------------------------------------------------------------------ checks
    def check_readings(self, arm: ArmState, hand: HandState, counts: np.ndarray, stamp: float, now: float) -> None:
        """Raise `SensorError` for stale or malformed readings, `SafetyError` for too much force."""
        counts = np.asarray(counts)
        if counts.shape != (NUM_TAXELS,):
            raise SensorError(f"taxel frame has shape {list(counts.shape)}, expected [{NUM_TAXELS}]")
        if not np.all(np.isfinite(counts)) or counts.min() < 0 or counts.max() > FULL_SCALE_COUNTS:
            bad = int(np.sum(~np.isfinite(counts) | (counts < 0) | (counts > FULL_SCALE_COUNTS)))
            raise SensorError(f"taxel frame has {bad} values outside 0..{FULL_SCALE_COUNTS}")
        for name, value, size in (("arm joints", arm.joints, 6), ("tcp position", arm.tcp_pos, 3),
                                  ("flange quaternion", arm.flange_quat, 4), ("hand joints", hand.joints, 6),
                                  ("hand targets", hand.targets, 6)):  # fmt: skip
            v = np.asarray(value)
            if v.shape != (size,) or not np.all(np.isfinite(v)):
                raise SensorError(f"{name} reading is malformed: shape {list(v.shape)}, finite {np.isfinite(v).all()}")
        for name, t in (("taxel frame", stamp), ("arm reading", arm.stamp), ("hand reading", hand.stamp)):
            if now - t > self.limits.stale_after_s:
                raise SensorError(f"stale {name}: {now - t:.3f} s old (limit {self.limits.stale_after_s} s)")
        if counts.max() > self.limits.max_taxel_counts:
            raise SafetyError(f"excessive contact force: a taxel reads {int(counts.max())} counts "
                              f"(limit {self.limits.max_taxel_counts})")  # fmt: skip

    def check_command(self, arm: ArmState, translation_m, rotation_vec_rad) -> None:
        """Raise `SafetyError` if the arm command exceeds a speed limit or leaves the box."""
        lim, eps = self.limits, 1e-9
        t, r = np.asarray(translation_m, np.float64), np.asarray(rotation_vec_rad, np.float64)
        if np.any(np.abs(t) > lim.max_translation_m + eps):
            raise SafetyError(f"translation {t.round(4).tolist()} m exceeds {lim.max_translation_m} m per tick")
        if np.any(np.abs(r) > lim.max_rotation_rad + eps):
            raise SafetyError(f"rotation {r.round(4).tolist()} rad exceeds {lim.max_rotation_rad} rad per tick")
        target = np.asarray(arm.tcp_pos) + t
        lo, hi = np.asarray(lim.workspace_lower), np.asarray(lim.workspace_upper)
        if np.any(target < lo) or np.any(target > hi):
            raise SafetyError(f"command would take the tool to {target.round(3).tolist()}, outside the workspace box "
                              f"{lo.round(3).tolist()}..{hi.round(3).tolist()}")  # fmt: skip

    # ------------------------------------------------------------------ the loop
    def tick(self) -> np.ndarray:
        """One read-check-act cycle; returns the student's action [12]."""
        now, t0 = self.clock.now(), time.perf_counter()
        arm, hand, frame = self.arm.read(), self.hand.read(), self.tactile.read()
        self.check_readings(arm, hand, frame.counts, frame.stamp, now)
        counts = np.asarray(frame.counts, np.float32)
        self.report.new_points += self.cloud.update(counts, self.kinematics.taxel_positions(arm, hand))
        f = self.student.frame(arm.tcp_pos, arm.flange_quat, arm.joints, hand.joints, counts, self.cloud)
        a = self.student.act(self.history.push(f), self.memory)
        scale = self.student.config["action_scale"]
        translation, rotation = a[:3] * scale[0], a[3:6] * scale[1]
        self.check_command(arm, translation, rotation)
        targets = np.asarray(hand.targets) + a[6:] * scale[2]
        clipped = np.clip(targets, self.hand_lower, self.hand_upper)
        self.report.clipped_hand_targets += int(np.sum(clipped != targets))
        self.arm.command_delta(translation, rotation)
        self.hand.command(clipped)
        self.report.step_ms.append((time.perf_counter() - t0) * 1e3)
        return a

    def run(self, max_ticks: int, done: Callable[[], bool] = lambda: False) -> LoopReport:
        """Tick at the fixed rate until `done()` or `max_ticks`; stops the robot on any `RobotStop`."""
        start = self.clock.now()
        try:
            for i in range(max_ticks):
                if done():
                    break
                self.tick()
                self.report.ticks += 1
                deadline = start + (i + 1) * self.period_s
                if self.clock.now() > deadline:
                    self.report.overruns += 1
                self.clock.sleep_until(deadline)
        except RobotStop as e:
            self.report.stopped = f"{type(e).__name__}: {e}"
            self.arm.stop()
            self.hand.stop()
            raise
        return self.report
