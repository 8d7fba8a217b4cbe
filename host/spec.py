"""The gripper's numbers and conventions, written down once.

Host, planner and simulator all read these; nothing else hard-codes a link
length, a joint index or a sensor channel.

Joint order of h_c (14-D, radians), zero pose and signs
-------------------------------------------------------

======  ============  =================================================  ========
index   name          joint                                              sensor
======  ============  =================================================  ========
0       rp1           RP joint of finger 1, about the palm normal (+z)   A0
1       rp2           RP joint of finger 2, about the palm normal (+z)   A1
2..5    f0.j1..f0.j4  thumb (finger 0) flexion joints 1..4               A2, A3
6..9    f1.j1..f1.j4  finger 1 flexion joints 1..4                       A4, A5
10..13  f2.j1..f2.j4  finger 2 flexion joints 1..4                       A6, A7
======  ============  =================================================  ========

- Palm frame: origin at the palm centre, +z the palm normal pointing out of the
  hand (the approach direction), +x towards finger 0 (the thumb).
- Finger m's base sits at radius 38 mm, angle 120 m degrees about +z.
- Zero pose: fingers straight along +z (open hand), RP joints at 0.
- Flexion joints are positive when closing (the fingertip moves towards the
  palm axis). RP joints, range 0..90 deg, are positive turning the finger
  towards the side opposite the thumb: finger 1 counter-clockwise about +z,
  finger 2 clockwise (`rp_direction`), so both at 60 deg face the thumb
  (a parallel gripper) and the two are mirror images of each other.
- Only joints 1 and 2 of each finger are sensed; joints 3 and 4 come from the
  sensor model (paper eq. 1), through the tendon displacement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike

DEG = math.pi / 180.0

N_FINGERS = 3
N_FLEXION = 4
N_RP = 2
N_JOINTS = N_RP + N_FINGERS * N_FLEXION  # 14 = D^h in the paper
N_SENSORS = 8

# The sensor board's ADC: the ATmega328P's 10-bit converter referenced to AVcc,
# which is also the joint sensors' supply (their rails). The datasheet's
# conversion is code = floor(Vin * 1024 / Vref), 0..1023. The firmware keeps its
# own copies (tests/test_device_constants.py holds them to these).
ADC_REF_MV = 5000.0  # AVcc, mV
ADC_STEPS = 1024  # 2**10 codes
ADC_MAX_COUNT = ADC_STEPS - 1


def counts_from_millivolts(millivolts: float) -> int:
    """The ADC's code for a pin voltage: floor(mV * 1024 / Vref), clipped to 0..1023."""
    return max(0, min(ADC_MAX_COUNT, int(millivolts * ADC_STEPS / ADC_REF_MV)))


def millivolts_from_counts(counts: float) -> float:
    """The pin voltage at the bottom of a code's step: counts * Vref / 1024 (mV)."""
    return counts * (ADC_REF_MV / ADC_STEPS)


class Finger(IntEnum):
    THUMB = 0
    F1 = 1
    F2 = 2


JOINT_NAMES: tuple[str, ...] = (
    "rp1",
    "rp2",
    *(f"f{m}.j{j}" for m in range(N_FINGERS) for j in range(1, N_FLEXION + 1)),
)

# The same joints by their names in the URDF (arm model and simulator), h_c order.
URDF_JOINT_NAMES: tuple[str, ...] = tuple(name.replace(".", "_") for name in JOINT_NAMES)
PALM_LINK = "palm"  # URDF link whose frame is the palm frame above
GRASP_FRAME = "grasp_frame"  # URDF frame at the palm centre (palm frame, fixed)


def finger_link_name(finger: int, link: int) -> str:
    """URDF link `link` (0 = base, 1..4) of `finger`: f0_base, f0_l1, ..."""
    return f"f{finger}_base" if link == 0 else f"f{finger}_l{link}"


def fingertip_frame(finger: int) -> str:
    """URDF frame at the tip of `finger`'s distal link (fixed to it)."""
    return f"f{finger}_tip"


# Sensor channel (A0..A7) -> index in h_c.
SENSOR_JOINTS: tuple[int, ...] = (0, 1, 2, 3, 6, 7, 10, 11)


def flexion_index(finger: int, joint: int) -> int:
    """Index in h_c of flexion joint `joint` (1..4) of `finger` (0..2)."""
    return N_RP + finger * N_FLEXION + (joint - 1)


def rp_direction(finger: int) -> int:
    """+1 if the RP joint of `finger` turns counter-clockwise about +z when
    positive, -1 if clockwise (finger 2 mirrors finger 1)."""
    rp_index(finger)
    return 1 if finger == 1 else -1


def rp_index(finger: int) -> int:
    """Index in h_c of the RP joint of finger 1 or 2 (the thumb has none)."""
    if finger not in (1, 2):
        raise ValueError(f"finger {finger} has no RP joint (only fingers 1 and 2 do)")
    return finger - 1


@dataclass(frozen=True)
class RPJointSpec:
    """The reconfigurable passive joint: friction, latch teeth, lock thresholds."""

    lower: float = 0.0
    upper: float = 90.0 * DEG
    tooth_pitch: float = 5.0 * DEG  # the latch locks at a multiple of this
    friction_torque: float = 0.08  # N m, ball-spring friction when unlocked
    lock_tension: float = 6.0  # N, tendon tension above which the latch engages
    unlock_tension: float = 2.0  # N, below which the springs retract it (hysteresis)
    latch_torque: float = 20.0  # N m, the most an engaged latch holds before a tooth slips
    latch_time_constant: float = 0.02  # s, the cam and latch follow the tension this slowly


@dataclass(frozen=True)
class FourBarSpec:
    """Joint 2: a cam pulley (non-linear tendon moment arm) and the spring-loaded
    constraint wire D of the four-bar (base A, link 1 B, pulley C on link 2).

    The linkage holds the angle of link 2 relative to the finger base,
    psi = q1 + q2, at 0 (link 2 parallel to the base) and acts on joints 1 and 2
    alike (a parallelogram). Forward (psi > 0) it yields to D, an extension
    spring with initial tension (GripperSpec.spring_preload[1], as joint torque)
    and stiffness (spring_stiffness[1]): the extensor of joint 2. Backward
    (psi < 0) it is the constraint that keeps the distal links parallel: rigid up
    to `backstop_torque`, then it slips (compliance against collisions) and a
    weak spring brings link 2 back. The tendon's moment arm at joint 2 is
    `moment_arm_min` while q2 <= `cam_start` and rises smoothly to
    joint_pulley_radii[1] at `cam_full`: early in the closing the tendon hardly
    turns joint 2 and link 2 stays parallel (pinch); when a contact stops the
    proximal link, the tension rises past D's initial tension, joint 2 passes the
    cam, the torque on it rises and the finger wraps (enveloping).
    """

    moment_arm_min: float = 0.0015  # m
    cam_start: float = 0.0 * DEG
    cam_full: float = 30.0 * DEG
    backstop_torque: float = 2.0  # N m: the parallel constraint yields (slips back) above this
    backstop_stiffness: float = 1.0  # N m / rad, psi < 0, what brings link 2 back after a slip
    backstop_damping: float = 0.002  # N m s / rad, psi < 0


@dataclass(frozen=True)
class TendonSpec:
    """The tendon between the drive pulley and the joints (Dyneema plus routing)."""

    stiffness: float = 4.0e4  # N/m, effective, in tension only (slack does not push)
    damping: float = 20.0  # N s/m, on the stretch rate while taut


@dataclass(frozen=True)
class BodySpec:
    """Masses and shapes of the links, for the URDF (simulator and arm model)."""

    link_masses: tuple[float, ...] = (0.025, 0.030, 0.020, 0.015, 0.012)  # kg, base first
    link_width: float = 0.020  # m, along the flexion axis (finger y)
    link_thickness: float = 0.016  # m, along finger x (pad to back)
    palm_body_radius: float = 0.045  # m, the palm disc (servos, board inside)
    palm_thickness: float = 0.050  # m, behind the palm plane (z <= 0)
    min_inertia: float = 5.0e-6  # kg m^2, floor on principal inertias (pulleys, pins, magnets)
    friction: float = 1.0  # Coulomb coefficient of the finger pads (rubber)
    joint_damping: float = 2.0e-4  # N m s / rad, viscous, flexion joints
    joint_friction: float = 0.002  # N m, Coulomb, flexion joints (pins and tendon guides)
    joint_effort: float = 5.0  # N m, URDF effort limit of the flexion joints
    joint_velocity: float = 10.0  # rad/s, URDF velocity limit


@dataclass(frozen=True)
class ArmMountSpec:
    """Where the palm sits on the arm: the back face of the palm on the flange."""

    arm_urdf: str = "kuka_iiwa/model.urdf"  # in pybullet_data
    flange_link: str = "lbr_iiwa_link_7"
    flange_offset: float = 0.045  # m, flange face along the flange link's +z


@dataclass(frozen=True)
class MotorParameters:
    """Datasheet figures of a servo model at 12 V (ROBOTIS e-Manual)."""

    stall_torque: float  # N m
    stall_current: float  # A
    no_load_speed: float  # rad/s

    @property
    def torque_constant(self) -> float:
        """N m per A at the output (near linear up to stall)."""
        return self.stall_torque / self.stall_current


SERVO_MODELS: dict[str, MotorParameters] = {
    "XM430-W350": MotorParameters(4.1, 2.3, 46 * 2 * math.pi / 60),
    "XM540-W270": MotorParameters(10.6, 4.4, 30 * 2 * math.pi / 60),
}


@dataclass(frozen=True)
class ServoSpec:
    finger: int
    servo_id: int
    model: str

    @property
    def motor(self) -> MotorParameters:
        return SERVO_MODELS[self.model]

    @property
    def torque_per_amp(self) -> float:
        return self.motor.torque_constant


@dataclass(frozen=True)
class GripperSpec:
    """Everything the paper and the drawings say about the gripper."""

    palm_radius: float = 0.038  # m
    finger_angles: tuple[float, ...] = (0.0, 120.0 * DEG, 240.0 * DEG)
    link_lengths: tuple[float, ...] = (0.026, 0.045, 0.025, 0.025, 0.020)  # m, base first
    flexion_lower: tuple[float, ...] = (0.0, -30.0 * DEG, 0.0, 0.0)
    flexion_upper: tuple[float, ...] = (100.0 * DEG, 100.0 * DEG, 90.0 * DEG, 80.0 * DEG)
    mass: float = 0.978  # kg
    rp: RPJointSpec = field(default_factory=RPJointSpec)
    servos: tuple[ServoSpec, ...] = (
        ServoSpec(0, 1, "XM540-W270"),
        ServoSpec(1, 2, "XM430-W350"),
        ServoSpec(2, 3, "XM430-W350"),
    )
    drive_pulley_radius: float = 0.010  # m, servo horn pulley: tendon mm per rad
    # Joint 2's entry is the cam's full radius (see FourBarSpec for its profile).
    # Distal radii small against the proximal one (r4 / L4 < r1 / finger length):
    # otherwise the tendon curls the fingertip first and it pushes the finger
    # off a flat object instead of closing on it in a pinch.
    joint_pulley_radii: tuple[float, ...] = (0.008, 0.006, 0.0025, 0.0012)  # m
    # Joint 2's entries here and in spring_preload are the four-bar wire D's spring.
    spring_stiffness: tuple[float, ...] = (0.05, 0.04, 0.02, 0.015)  # N m / rad
    # Extension springs' initial tension, as joint torque at q = 0.
    spring_preload: tuple[float, ...] = (0.01, 0.03, 0.04, 0.03)  # N m
    four_bar: FourBarSpec = field(default_factory=FourBarSpec)
    tendon: TendonSpec = field(default_factory=TendonSpec)
    body: BodySpec = field(default_factory=BodySpec)
    sensor_mv_per_rad: float = 4000.0 / (120.0 * DEG)  # ratiometric magnetic sensor
    # Sensor output at joint angle 0, per channel A0..A7. Joint 2 bends back to
    # -30 deg in the parallel phase, so its sensors (A3, A5, A7) are mounted with
    # their zero higher, to keep the whole range inside the 0..5 V rails.
    sensor_zero_mv: tuple[float, ...] = (500.0, 500.0, 500.0, 1500.0, 500.0, 1500.0, 500.0, 1500.0)

    @property
    def name(self) -> str:
        return "rpgrip-3f-2rp"

    @property
    def palm_mass(self) -> float:
        """What the fingers leave of the total mass (palm, servos, board)."""
        return self.mass - N_FINGERS * sum(self.body.link_masses)


def joint_limits(spec: GripperSpec | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper limits (14,) of h_c in the joint order above (rad)."""
    spec = spec or DEFAULT_SPEC
    lo = np.empty(N_JOINTS)
    hi = np.empty(N_JOINTS)
    lo[:N_RP], hi[:N_RP] = spec.rp.lower, spec.rp.upper
    for m in range(N_FINGERS):
        s = flexion_index(m, 1)
        lo[s : s + N_FLEXION] = spec.flexion_lower
        hi[s : s + N_FLEXION] = spec.flexion_upper
    return lo, hi


def cam_arm_integral(q2: ArrayLike, spec: GripperSpec | None = None) -> np.ndarray:
    """The integral of joint 2's cam ramp (its moment arm's smoothstep, linear past
    `cam_full`) from the cam's start to q2 (rad, batched; 0 before the cam)."""
    fb = (spec or DEFAULT_SPEC).four_bar
    width = fb.cam_full - fb.cam_start
    x = np.clip((np.asarray(q2, dtype=float) - fb.cam_start) / width, 0.0, None)
    inside = x * x * x - 0.5 * x**4
    return np.asarray(width * np.where(x >= 1.0, 0.5 + (x - 1.0), inside))


def joint2_take_up(q2: ArrayLike, spec: GripperSpec | None = None) -> np.ndarray:
    """Tendon taken up by joint 2 from q2 = 0 to q2 (m, batched): the integral of
    its moment arm over the four-bar's cam (`FourBarSpec`). Not linear in q2,
    which is why the sensor model takes it as a term of its own."""
    spec = spec or DEFAULT_SPEC
    fb = spec.four_bar
    r_max = spec.joint_pulley_radii[1]
    q = np.asarray(q2, dtype=float)
    rise = cam_arm_integral(q, spec) - cam_arm_integral(0.0, spec)
    return np.asarray(fb.moment_arm_min * q + (r_max - fb.moment_arm_min) * rise)


DEFAULT_SPEC = GripperSpec()
DEFAULT_ARM_MOUNT = ArmMountSpec()
