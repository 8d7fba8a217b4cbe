"""The gripper's magnetic joint sensors: true joint angles -> the 8 pin voltages.

    sensors = JointSensors.for_physics(physics)            # errors on, seed 0
    board = SensorBoardEmulator(source=sensors)            # or FirmwareBoard(source=sensors)

Channel c (A0..A7) measures h_c[SENSOR_JOINTS[c]] (the RP joints and flexion
joints 1, 2 of each finger). A sensor's nominal output is the spec's
``sensor_zero_mv + sensor_mv_per_rad * angle``; a real one deviates:

- `gain_error`: each channel's gain is off by a relative amount drawn once
  (normal, this rms) per seed;
- `offset_error_mv`: each channel's zero is off by a fixed amount (mV rms);
- `noise_mv`: white noise on every reading (mV rms); driven by a physics loop
  (`next_reading` as a step callback), one draw a physics step, so the noise a
  reading carries depends on the simulated time it is taken at, never on how
  fast the wall clock runs the simulation;
- the output saturates at the supply rails (0 .. 5 V): a ratiometric sensor
  cannot go below 0 V, so a joint far below its zero reads 0.

Quantisation is the ADC's (the board emulator or the firmware in simavr does
it). Joints 3 and 4 of each finger have no sensor: the host estimates them
with its linear sensor model from the motor position, against physics whose
coupling is not linear (cam, four-bar, spring preloads, tendon stretch,
contacts) -- that error is real and meant to be. `SensorErrors.off()` turns
every error off for debugging (the voltages are then the nominal ones).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rpgrip.host.spec import ADC_REF_MV, DEFAULT_SPEC, N_SENSORS, SENSOR_JOINTS, GripperSpec
from rpgrip.sim.gripper_physics import GripperPhysics

NOISE_BLOCK_STEPS = 1024  # physics steps of sensor noise drawn at once


@dataclass(frozen=True)
class SensorErrors:
    """Named sensor error parameters; `enabled=False` (see `off()`) turns all off."""

    noise_mv: float = 2.0  # rms white noise per reading
    gain_error: float = 0.02  # rms relative gain deviation per channel (fixed per seed)
    offset_error_mv: float = 15.0  # rms zero deviation per channel (fixed per seed)
    seed: int = 0
    enabled: bool = True

    @classmethod
    def off(cls) -> SensorErrors:
        """No errors at all: nominal, noise-free voltages."""
        return cls(noise_mv=0.0, gain_error=0.0, offset_error_mv=0.0, enabled=False)


class JointSensors:
    """A `VoltageSource`: called with a time, returns the 8 pin voltages (mV) for
    the joint angles `angles()` returns (the simulator's latest snapshot)."""

    def __init__(
        self,
        angles: Callable[[], np.ndarray],
        spec: GripperSpec = DEFAULT_SPEC,
        errors: SensorErrors | None = None,
    ) -> None:
        self.angles = angles
        self.spec = spec
        self.errors = errors if errors is not None else SensorErrors()
        e = self.errors
        rng = np.random.default_rng(e.seed)
        if e.enabled:
            self.gain = spec.sensor_mv_per_rad * (
                1.0 + e.gain_error * rng.standard_normal(N_SENSORS)
            )
            zero = np.asarray(spec.sensor_zero_mv, dtype=float)
            self.zero = zero + e.offset_error_mv * rng.standard_normal(N_SENSORS)
        else:
            self.gain = np.full(N_SENSORS, spec.sensor_mv_per_rad)
            self.zero = np.asarray(spec.sensor_zero_mv, dtype=float).copy()
        self._noise = np.random.default_rng([e.seed, 1])
        self._lock = threading.Lock()  # the generator is not thread-safe
        self._joints = list(SENSOR_JOINTS)
        self._step_noise: np.ndarray | None = None  # set once a loop drives it
        self._block = np.empty((0, N_SENSORS))  # the steps' standard normals, drawn ahead
        self._block_row = 0

    def next_reading(self, _sim_time: float = 0.0) -> None:
        """Draw the noise of the readings until the next physics step (a step
        callback); once called, readings no longer draw their own. The draws come
        in blocks of steps: the same numbers as one draw a step (numpy's generator
        fills rows in stream order), a tenth of the cost."""
        if self.errors.enabled and self.errors.noise_mv > 0:
            with self._lock:
                if self._block_row >= len(self._block):
                    self._block = self._noise.standard_normal((NOISE_BLOCK_STEPS, N_SENSORS))
                    self._block_row = 0
                self._step_noise = self.errors.noise_mv * self._block[self._block_row]
                self._block_row += 1

    @classmethod
    def for_physics(
        cls, physics: GripperPhysics, errors: SensorErrors | None = None
    ) -> JointSensors:
        """Sensors on a `GripperPhysics` (its latest snapshot's true angles)."""
        return cls(lambda: physics.snapshot.h_c, physics.spec, errors)

    def ideal_mv(self, h_c: np.ndarray) -> np.ndarray:
        """This sensor set's voltages for joint angles `h_c` (14,), without noise."""
        sensed = np.asarray(h_c, dtype=float)[self._joints]
        out: np.ndarray = np.clip(self.zero + self.gain * sensed, 0.0, ADC_REF_MV)
        return out

    def voltages(self, h_c: np.ndarray) -> np.ndarray:
        """One reading (8,) in mV for joint angles `h_c`, noise included."""
        sensed = np.asarray(h_c, dtype=float)[self._joints]
        mv = self.zero + self.gain * sensed
        if self.errors.enabled and self.errors.noise_mv > 0:
            stepped = self._step_noise
            if stepped is not None:
                mv = mv + stepped
            else:
                with self._lock:
                    mv = mv + self.errors.noise_mv * self._noise.standard_normal(N_SENSORS)
        out: np.ndarray = np.clip(mv, 0.0, ADC_REF_MV)
        return out

    def __call__(self, t: float) -> list[float]:
        return [float(v) for v in self.voltages(self.angles())]


__all__ = ["JointSensors", "SensorErrors"]
