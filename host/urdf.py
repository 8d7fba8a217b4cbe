"""URDF of the gripper, and of the KUKA iiwa with the gripper on its flange,
generated from `rpgrip.host.spec` (no numbers of their own).

    from rpgrip.host.urdf import write_gripper_urdf, write_arm_gripper_urdf
    gripper = write_gripper_urdf()        # build/models/rpgrip_gripper.urdf
    arm = write_arm_gripper_urdf()        # build/models/iiwa_rpgrip.urdf

Both load in pybullet (`loadURDF`) and Pinocchio (`buildModelFromUrdf`,
`buildGeomFromUrdf`). Frames follow the spec's table: link `palm` is the palm
frame (+z the palm normal out of the hand, +x towards the thumb); finger m's
base `f{m}_base` sits at radius `palm_radius`, angle 120 m degrees, with +x
towards the palm axis; link `f{m}_l{k}` has its frame at flexion joint
`f{m}_j{k}` (axis +y, positive closing), at the far end of the link before it,
exactly as `rpgrip.host.finger_kinematics.finger_link_poses`. The RP joints
`rp1`, `rp2` turn the finger bases about +z and -z (0..90 deg, mirror images); the thumb's base is
fixed (`f0_mount`). Fixed frames: `f{m}_tip` at each distal link's tip and
`grasp_frame` at the palm centre.

Bodies: the palm is a disc behind the palm plane (it carries the servos: the
mass the fingers leave of the total); each finger link is a box along its
finger's +z (mass and section from `spec.body`, principal inertias floored at
`body.min_inertia`). The arm's meshes are referenced by absolute path into
pybullet_data, not copied.
"""

from __future__ import annotations

import math
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from rpgrip.host.spec import (
    DEFAULT_ARM_MOUNT,
    DEFAULT_SPEC,
    GRASP_FRAME,
    N_FINGERS,
    N_FLEXION,
    PALM_LINK,
    ArmMountSpec,
    GripperSpec,
    finger_link_name,
    fingertip_frame,
    rp_direction,
)

GRIPPER_FILE = "rpgrip_gripper.urdf"
ARM_GRIPPER_FILE = "iiwa_rpgrip.urdf"
FLANGE_JOINT = "flange_to_palm"
FRAME_MASS = 1e-5  # kg, the massless frames (tips, grasp frame): pybullet wants a mass
FRAME_INERTIA = 1e-9  # kg m^2, idem (rigidly attached: no effect on stability)
_MATERIALS = {"rpgrip_palm": "0.25 0.25 0.28 1", "rpgrip_finger": "0.95 0.55 0.15 1"}


def default_model_dir() -> Path:
    """build/models/ of the checkout (or of the working directory when installed)."""
    root = Path(__file__).resolve().parents[1]
    if not (root / "pyproject.toml").exists():
        root = Path.cwd()
    return root / "build" / "models"


@dataclass(frozen=True)
class Inertial:
    """Mass (kg), centre of mass in the link frame (m) and principal inertias
    about it along the link frame's axes (kg m^2)."""

    mass: float
    com: tuple[float, float, float]
    diag: tuple[float, float, float]


def _box_inertial(mass: float, size: tuple[float, float, float], floor: float) -> Inertial:
    """A box along +z from the link frame (a finger segment)."""
    sx, sy, sz = size
    diag = (
        mass * (sy * sy + sz * sz) / 12,
        mass * (sx * sx + sz * sz) / 12,
        mass * (sx * sx + sy * sy) / 12,
    )
    return Inertial(
        mass, (0.0, 0.0, sz / 2), (max(floor, diag[0]), max(floor, diag[1]), max(floor, diag[2]))
    )


def link_inertials(spec: GripperSpec = DEFAULT_SPEC) -> dict[str, Inertial]:
    """Every gripper link's inertial, by URDF link name (the massless frames left out).

    pybullet computes inertia from the collision shapes unless a URDF is loaded
    with URDF_USE_INERTIA_FROM_FILE; `GripperPhysics` sets these through
    changeDynamics so the model is the same either way.
    """
    body = spec.body
    radius, thick, mass = body.palm_body_radius, body.palm_thickness, spec.palm_mass
    side = mass * (3 * radius * radius + thick * thick) / 12
    out = {
        PALM_LINK: Inertial(mass, (0.0, 0.0, -thick / 2), (side, side, mass * radius * radius / 2))
    }
    section = (body.link_thickness, body.link_width)
    for m in range(N_FINGERS):
        for k in range(N_FLEXION + 1):
            size = (*section, spec.link_lengths[k])
            out[finger_link_name(m, k)] = _box_inertial(body.link_masses[k], size, body.min_inertia)
    return out


# --- element helpers -----------------------------------------------------------
def _fmt(*values: float) -> str:
    return " ".join(repr(float(v)) for v in values)


def _origin(parent: ET.Element, xyz: tuple[float, ...], rpy: tuple[float, ...] = (0, 0, 0)) -> None:
    ET.SubElement(parent, "origin", xyz=_fmt(*xyz), rpy=_fmt(*rpy))


def _inertial(link: ET.Element, inertial: Inertial) -> None:
    el = ET.SubElement(link, "inertial")
    _origin(el, inertial.com)
    ET.SubElement(el, "mass", value=_fmt(inertial.mass))
    ixx, iyy, izz = inertial.diag
    ET.SubElement(
        el, "inertia", ixx=_fmt(ixx), ixy="0", ixz="0", iyy=_fmt(iyy), iyz="0", izz=_fmt(izz)
    )


def _box_link(name: str, inertial: Inertial, size: tuple[float, float, float]) -> ET.Element:
    """A link whose body is a box along +z from its frame (a finger segment)."""
    link = ET.Element("link", name=name)
    _inertial(link, inertial)
    center = (0.0, 0.0, size[2] / 2)
    for kind in ("visual", "collision"):
        el = ET.SubElement(link, kind)
        _origin(el, center)
        ET.SubElement(ET.SubElement(el, "geometry"), "box", size=_fmt(*size))
        if kind == "visual":
            ET.SubElement(el, "material", name="rpgrip_finger")
    return link


def _frame_link(name: str) -> ET.Element:
    link = ET.Element("link", name=name)
    _inertial(link, Inertial(FRAME_MASS, (0.0, 0.0, 0.0), (FRAME_INERTIA,) * 3))
    return link


def _joint(
    name: str,
    kind: str,
    parent: str,
    child: str,
    xyz: tuple[float, ...],
    rpy: tuple[float, ...] = (0, 0, 0),
    axis: tuple[float, ...] | None = None,
    limit: tuple[float, float, float, float] | None = None,
    damping: float | None = None,
) -> ET.Element:
    joint = ET.Element("joint", name=name, type=kind)
    _origin(joint, xyz, rpy)
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    if axis is not None:
        ET.SubElement(joint, "axis", xyz=_fmt(*axis))
    if limit is not None:
        lower, upper, effort, velocity = limit
        ET.SubElement(
            joint,
            "limit",
            lower=_fmt(lower),
            upper=_fmt(upper),
            effort=_fmt(effort),
            velocity=_fmt(velocity),
        )
    if damping is not None:
        ET.SubElement(joint, "dynamics", damping=_fmt(damping), friction="0")
    return joint


# --- the gripper ---------------------------------------------------------------
def gripper_elements(spec: GripperSpec = DEFAULT_SPEC) -> list[ET.Element]:
    """The gripper's links and joints, root link `palm` (no <robot> around them)."""
    body = spec.body
    inertials = link_inertials(spec)
    out: list[ET.Element] = []

    palm = ET.Element("link", name=PALM_LINK)
    _inertial(palm, inertials[PALM_LINK])
    thick = body.palm_thickness
    for kind in ("visual", "collision"):
        el = ET.SubElement(palm, kind)
        _origin(el, (0.0, 0.0, -thick / 2))
        ET.SubElement(
            ET.SubElement(el, "geometry"),
            "cylinder",
            radius=_fmt(body.palm_body_radius),
            length=_fmt(thick),
        )
        if kind == "visual":
            ET.SubElement(el, "material", name="rpgrip_palm")
    out.append(palm)
    out.append(_frame_link(GRASP_FRAME))
    out.append(_joint(f"{GRASP_FRAME}_joint", "fixed", PALM_LINK, GRASP_FRAME, (0, 0, 0)))

    lengths = spec.link_lengths
    section = (body.link_thickness, body.link_width)
    for m in range(N_FINGERS):
        phi = spec.finger_angles[m]
        mount = (spec.palm_radius * math.cos(phi), spec.palm_radius * math.sin(phi), 0.0)
        # The finger frame's +x points at the palm axis: the mount angle plus pi.
        rpy = (0.0, 0.0, phi + math.pi)
        base = finger_link_name(m, 0)
        out.append(_box_link(base, inertials[base], (*section, lengths[0])))
        if m == 0:
            out.append(_joint(f"f{m}_mount", "fixed", PALM_LINK, base, mount, rpy))
        else:
            rp = spec.rp
            out.append(
                _joint(
                    f"rp{m}",
                    "revolute",
                    PALM_LINK,
                    base,
                    mount,
                    rpy,
                    axis=(0, 0, rp_direction(m)),
                    limit=(rp.lower, rp.upper, rp.latch_torque, body.joint_velocity),
                    damping=0.0,
                )
            )
        for k in range(1, N_FLEXION + 1):
            parent, child = finger_link_name(m, k - 1), finger_link_name(m, k)
            out.append(_box_link(child, inertials[child], (*section, lengths[k])))
            limit = (
                spec.flexion_lower[k - 1],
                spec.flexion_upper[k - 1],
                body.joint_effort,
                body.joint_velocity,
            )
            out.append(
                _joint(
                    f"f{m}_j{k}",
                    "revolute",
                    parent,
                    child,
                    (0.0, 0.0, lengths[k - 1]),
                    axis=(0, 1, 0),
                    limit=limit,
                    damping=0.0,
                )
            )
        tip = fingertip_frame(m)
        out.append(_frame_link(tip))
        out.append(
            _joint(
                f"{tip}_joint",
                "fixed",
                finger_link_name(m, N_FLEXION),
                tip,
                (0.0, 0.0, lengths[N_FLEXION]),
            )
        )
    return out


def _materials() -> list[ET.Element]:
    out = []
    for name, rgba in _MATERIALS.items():
        mat = ET.Element("material", name=name)
        ET.SubElement(mat, "color", rgba=rgba)
        out.append(mat)
    return out


def _to_text(robot: ET.Element) -> str:
    ET.indent(robot, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def gripper_urdf(spec: GripperSpec = DEFAULT_SPEC) -> str:
    """The gripper alone, root link `palm`."""
    robot = ET.Element("robot", name=spec.name)
    robot.append(ET.Comment(" generated by rpgrip.host.urdf from rpgrip.host.spec: do not edit "))
    robot.extend(_materials())
    robot.extend(gripper_elements(spec))
    return _to_text(robot)


def arm_gripper_urdf(
    spec: GripperSpec = DEFAULT_SPEC, mount: ArmMountSpec = DEFAULT_ARM_MOUNT
) -> str:
    """pybullet_data's arm (`mount.arm_urdf`) with the palm fixed on its flange: the
    palm's back face on the flange face, palm +z along the flange link's +z."""
    import pybullet_data

    arm_path = Path(pybullet_data.getDataPath()) / mount.arm_urdf
    robot = ET.parse(arm_path).getroot()
    for mesh in robot.iter("mesh"):
        filename = mesh.get("filename", "")
        if filename and not os.path.isabs(filename) and "://" not in filename:
            mesh.set("filename", str((arm_path.parent / filename).resolve()))
    links = {link.get("name") for link in robot.iter("link")}
    if mount.flange_link not in links:
        raise ValueError(f"{arm_path} has no link {mount.flange_link!r} to mount the gripper on")
    robot.set("name", f"{robot.get('name')}_{spec.name}")
    note = f" {mount.arm_urdf} (pybullet_data) + {spec.name} on {mount.flange_link}: generated "
    robot.insert(0, ET.Comment(note + "by rpgrip.host.urdf, do not edit "))
    robot.extend(_materials())
    robot.extend(gripper_elements(spec))
    offset = mount.flange_offset + spec.body.palm_thickness
    robot.append(_joint(FLANGE_JOINT, "fixed", mount.flange_link, PALM_LINK, (0.0, 0.0, offset)))
    return _to_text(robot)


def _write_atomic(path: Path, text: str) -> Path:
    """Write through a temporary file in the same folder: readers (another test, the
    simulator process) never see a half-written model."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_gripper_urdf(path: str | Path | None = None, spec: GripperSpec = DEFAULT_SPEC) -> Path:
    """Write the gripper URDF (default build/models/rpgrip_gripper.urdf); returns its path."""
    target = Path(path) if path is not None else default_model_dir() / GRIPPER_FILE
    return _write_atomic(target, gripper_urdf(spec))


def write_arm_gripper_urdf(
    path: str | Path | None = None,
    spec: GripperSpec = DEFAULT_SPEC,
    mount: ArmMountSpec = DEFAULT_ARM_MOUNT,
) -> Path:
    """Write the arm + gripper URDF (default build/models/iiwa_rpgrip.urdf); returns its path."""
    target = Path(path) if path is not None else default_model_dir() / ARM_GRIPPER_FILE
    return _write_atomic(target, arm_gripper_urdf(spec, mount))
