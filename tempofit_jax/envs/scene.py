"""MJCF scene building blocks: table, Cartesian two-finger gripper, cameras, primitives.

Everything is built from MuJoCo primitives (plane / box / cylinder / sphere) with an explicit
``rgba`` on every geom (the renderer reads colours from the model). Geometry constants live here
so tasks and experts agree on heights.

Collision plan (``contype`` / ``conaffinity`` bits), chosen so that MJX checks only the pairs
that matter:
  * bit 1: gripper fingers            (contype 1, conaffinity 0)
  * bit 2: graspable parts             (contype 2, conaffinity 1 | 4): cube, pot, cup knobs,
                                        drawer handles; collide with fingers and drawer walls
  * bit 4: drawer walls               (contype 4, conaffinity 0): push the cube inside a drawer
Objects rest on the table through a lower joint limit on their vertical slide joint instead of
a contact, and have no rotational freedom (three slide joints), so nothing tumbles and the
table never enters collision detection. Everything else is visual only (contype 0).
"""

from __future__ import annotations

import dataclasses

# --- gripper geometry (metres) ---------------------------------------------------------------
PALM_HALF = (0.03, 0.055, 0.01)
FINGER_HALF = (0.012, 0.006, 0.03)
FINGER_BODY_Z = -(PALM_HALF[2] + FINGER_HALF[2])  # finger centre below the hand origin
FINGER_OPEN = 0.05  # finger-centre offset from the hand axis when open
FINGER_CLOSED = 0.004  # commanded offset when closed (force-limited, squeezes what it holds)
HAND_HOME = (0.0, -0.12, 0.22)
HAND_LOW = (-0.3, -0.3, 0.075)  # lowest z keeps the fingertips 5 mm above the table
HAND_HIGH = (0.3, 0.32, 0.3)
CUBE_HALF = 0.02


def hand_z_for_finger_centre(z: float) -> float:
    """Hand-origin height that puts the finger centres at height ``z``."""
    return z - FINGER_BODY_Z


def fmt(v) -> str:
    return " ".join(f"{float(x):.5g}" for x in v)


@dataclasses.dataclass
class Scene:
    """Accumulates MJCF snippets; ``xml()`` returns the full model."""

    name: str
    physics_dt: float
    iterations: int
    ls_iterations: int
    world: list[str] = dataclasses.field(default_factory=list)
    bodies: list[str] = dataclasses.field(default_factory=list)
    actuators: list[str] = dataclasses.field(default_factory=list)

    def static_box(self, name, pos, half, rgba, *, contype=0):
        self.world.append(
            f'<geom name="{name}" type="box" pos="{fmt(pos)}" size="{fmt(half)}" '
            f'rgba="{fmt(rgba)}" contype="{contype}" conaffinity="0"/>'
        )

    def static_cylinder(self, name, pos, radius, half_h, rgba):
        self.world.append(
            f'<geom name="{name}" type="cylinder" pos="{fmt(pos)}" size="{radius:.5g} {half_h:.5g}" '
            f'rgba="{fmt(rgba)}" contype="0" conaffinity="0"/>'
        )

    def slide_body(self, name, geoms: list[str], *, mass=0.05, damping=4.0, z_range=(0.0, 0.4),
                   xy_range=0.5):
        """A body with x / y / z slide joints at the world origin (qpos = absolute offset).

        The z joint's lower limit is the resting height on the table.
        """
        self.bodies.append(
            f'<body name="{name}" pos="0 0 0">'
            f'<joint name="{name}_x" type="slide" axis="1 0 0" range="{-xy_range} {xy_range}" '
            f'damping="{damping}"/>'
            f'<joint name="{name}_y" type="slide" axis="0 1 0" range="{-xy_range} {xy_range}" '
            f'damping="{damping}"/>'
            f'<joint name="{name}_z" type="slide" axis="0 0 1" range="{z_range[0]:.5g} {z_range[1]:.5g}" '
            f'damping="0.5"/>'
            f'<inertial pos="0 0 0" mass="{mass}" diaginertia="1e-5 1e-5 1e-5"/>'
            + "".join(geoms)
            + "</body>"
        )

    def raw_body(self, xml: str):
        self.bodies.append(xml)

    def xml(self) -> str:
        gripper = _gripper_xml()
        return (
            f'<mujoco model="{self.name}">'
            f'<compiler angle="radian" autolimits="true"/>'
            f'<option timestep="{self.physics_dt}" iterations="{self.iterations}" '
            f'ls_iterations="{self.ls_iterations}" integrator="implicitfast" cone="pyramidal">'
            f'<flag eulerdamp="disable"/></option>'
            f'<custom><numeric name="max_contact_points" data="16"/>'
            f'<numeric name="max_geom_pairs" data="8"/></custom>'
            f'<default><geom contype="0" conaffinity="0" friction="1.5 0.005 0.0001" '
            f'solref="0.01 1" solimp="0.95 0.99 0.001"/></default>'
            f'<visual><headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6"/></visual>'
            f'<worldbody>'
            f'<light name="sun" pos="0.3 -0.4 1.2" dir="-0.25 0.35 -1" directional="true" '
            f'diffuse="0.8 0.8 0.8"/>'
            f'<geom name="table" type="plane" size="0.8 0.8 0.02" rgba="0.55 0.45 0.35 1" '
            f'contype="0" conaffinity="0"/>'
            f'<camera name="base" pos="0 0.55 0.75" xyaxes="-1 0 0 0 -0.8166 0.5772" fovy="42"/>'
            + "".join(self.world)
            + gripper
            + "".join(self.bodies)
            + "</worldbody><actuator>"
            + _gripper_actuators()
            + "".join(self.actuators)
            + "</actuator></mujoco>"
        )


def _gripper_xml() -> str:
    fz = FINGER_BODY_Z
    finger_geom = (
        f'type="box" size="{fmt(FINGER_HALF)}" rgba="0.85 0.85 0.9 1" contype="1" conaffinity="0" '
        f'friction="1.5 0.005 0.0001"'
    )
    lo, hi = HAND_LOW, HAND_HIGH
    return (
        '<body name="hand" pos="0 0 0" gravcomp="1">'
        f'<joint name="hand_x" type="slide" axis="1 0 0" range="{lo[0]} {hi[0]}" damping="30"/>'
        f'<joint name="hand_y" type="slide" axis="0 1 0" range="{lo[1]} {hi[1]}" damping="30"/>'
        f'<joint name="hand_z" type="slide" axis="0 0 1" range="{lo[2]} {hi[2]}" damping="30"/>'
        '<inertial pos="0 0 0" mass="0.5" diaginertia="1e-3 1e-3 1e-3"/>'
        f'<geom name="palm" type="box" size="{fmt(PALM_HALF)}" rgba="0.2 0.2 0.25 1"/>'
        '<geom name="wrist_post" type="cylinder" pos="0 0 0.05" size="0.012 0.04" rgba="0.3 0.3 0.35 1"/>'
        '<camera name="wrist" pos="0 0 -0.012" xyaxes="1 0 0 0 1 0" fovy="80"/>'
        f'<body name="finger_l" pos="0 0 {fz:.5g}" gravcomp="1">'
        f'<joint name="finger_l" type="slide" axis="0 1 0" range="0.0 {FINGER_OPEN + 0.005}" damping="6"/>'
        '<inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>'
        f'<geom name="finger_l" {finger_geom}/></body>'
        f'<body name="finger_r" pos="0 0 {fz:.5g}" gravcomp="1">'
        f'<joint name="finger_r" type="slide" axis="0 -1 0" range="0.0 {FINGER_OPEN + 0.005}" damping="6"/>'
        '<inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>'
        f'<geom name="finger_r" {finger_geom}/></body>'
        '</body>'
    )


def _gripper_actuators() -> str:
    return (
        '<position name="act_x" joint="hand_x" kp="800" forcerange="-60 60"/>'
        '<position name="act_y" joint="hand_y" kp="800" forcerange="-60 60"/>'
        '<position name="act_z" joint="hand_z" kp="800" forcerange="-60 60"/>'
        '<position name="act_fl" joint="finger_l" kp="300" forcerange="-8 8"/>'
        '<position name="act_fr" joint="finger_r" kp="300" forcerange="-8 8"/>'
    )


# --- object snippets ------------------------------------------------------------------------

def cube_geom(name, rgba, half=CUBE_HALF) -> str:
    """A graspable cube centred on its body (its z joint rests at ``half``)."""
    return (
        f'<geom name="{name}" type="box" size="{half} {half} {half}" rgba="{fmt(rgba)}" '
        f'contype="2" conaffinity="5"/>'
    )


def visual_box(name, pos, half, rgba) -> str:
    return (
        f'<geom name="{name}" type="box" pos="{fmt(pos)}" size="{fmt(half)}" rgba="{fmt(rgba)}" '
        f'contype="0" conaffinity="0"/>'
    )


def collide_box(name, pos, half, rgba, contype, conaffinity) -> str:
    return (
        f'<geom name="{name}" type="box" pos="{fmt(pos)}" size="{fmt(half)}" rgba="{fmt(rgba)}" '
        f'contype="{contype}" conaffinity="{conaffinity}"/>'
    )


def button(scene: Scene, name, pos, rgba, radius=0.028):
    """A flat push button (visual; presses are detected from the fingertip position)."""
    scene.static_cylinder(f"{name}_base", (pos[0], pos[1], 0.004), radius + 0.008, 0.004,
                          (0.25, 0.25, 0.25, 1))
    scene.static_cylinder(name, (pos[0], pos[1], 0.012), radius, 0.006, rgba)


BUTTON_RADIUS = 0.028
BUTTON_PRESS_FINGERTIP_Z = 0.012  # a press: fingertips below this, hand over the button
FINGERTIP_BELOW_HAND = -FINGER_BODY_Z + FINGER_HALF[2]
