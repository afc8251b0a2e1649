"""Geometry of the three pegs of thesis chapter 4 and of their holes: one source of truth.

``scripts/make_pegs.py`` writes the SDF models from these specs; the environment, the scripted
demonstrator and the tests read the same specs (extraction paths, extraction test).

Frames (all SI: metres, radians):

- H, the hole frame: origin on the channel axis in the plane of the mouth, z up. The channel
  descends from the mouth; at orientation 0° a slanted or curved channel leans toward −x of H.
- P, the peg frame: coincides with H when the peg is seated. The peg is a vertical cylinder
  head (above the mouth, what the gripper holds) on a shank of square boxes that fills the
  channel with ``(channel_width − peg_width) / 2`` clearance on every side.

Shapes:

- ``vertical``: straight channel, depth ``length``.
- ``slanted``: straight channel at ``slant_rad`` from the vertical, leaning toward −x of H.
- ``curved``: circular arc of radius ``radius`` through ``arc_rad``; it starts vertical at the
  mouth and bends toward −x of H. Its centre C lies at (−radius, 0, 0) in H.

Extraction path (``peg_pose_on_path``): the peg pose X_HP(s) for s ∈ [0, 1], along the
channel (straight: translation along the axis; curved: rotation about C's y axis) and then a
short vertical lift that clears the mouth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

PEG_NAMES = ("vertical", "slanted", "curved")


@dataclass(frozen=True)
class Box:
    """A box of ``size`` [m] (x, y, z) at pose ``X`` in its body frame."""

    size: tuple[float, float, float]
    X: RigidTransform


@dataclass(frozen=True)
class PegSpec:
    """One peg and its hole (see the module docstring for frames)."""

    name: str
    shape: str
    """'vertical', 'slanted' or 'curved'."""
    peg_width_m: float = 0.016
    """Side of the peg's square shank [m]."""
    channel_width_m: float = 0.022
    """Side of the channel's square cross-section [m] (3 mm clearance per side)."""
    wall_m: float = 0.005
    """Thickness of the wall pieces [m]."""
    head_radius_m: float = 0.008
    """Radius of the cylinder head the gripper holds [m]."""
    head_length_m: float = 0.032
    """Length of the head above the mouth [m]."""
    length_m: float = 0.050
    """Shank length along its axis (straight shapes) [m]."""
    slant_rad: float = math.radians(45.0)
    """Inclination of a slanted channel from the vertical [rad]."""
    radius_m: float = 0.050
    """Centre-line radius of a curved channel [m]."""
    arc_rad: float = math.radians(60.0)
    """Arc swept by a curved channel [rad]."""
    arc_pieces: int = 12
    """Wall pieces per curved wall (the field notes: 12 per 60° of arc)."""
    peg_pieces: int = 6
    """Shank boxes of a curved peg."""
    bottom_gap_m: float = 0.001
    """Gap between the seated peg's end and the channel's bottom cap [m]."""
    lift_m: float = 0.012
    """Vertical lift at the end of the extraction path [m]."""
    density_kg_m3: float = 620.0
    """Effective density of the printed peg (PLA at about 50 % infill) [kg/m³]."""
    hole_x_m: float = 0.20
    """Distance of the hole's mouth from the arm's base axis [m]: where the arm can follow
    the whole extraction path at every orientation with a ±5° pitch margin (a slanted
    channel leaning toward the arm, orientation 0°, is pulled out *away* from the base: at
    0.20 m its exit lies 5 mm inside the arm's reach and a 5° pitch error makes it
    unreachable, so the slanted hole sits at 0.18 m; the curved exit needs 0.20 m)."""

    # ------------------------------------------------------------------ shank geometry
    def _axis_frame(self, s_m: float) -> RigidTransform:
        """Pose in H of the channel's centre-line frame at arc length ``s_m`` below the mouth.

        The frame's z axis points up the channel (out of the hole), y is H's y.
        """
        if self.shape == "vertical":
            return RigidTransform([0.0, 0.0, -s_m])
        if self.shape == "slanted":
            a = self.slant_rad
            R = RotationMatrix.MakeYRotation(a)  # z axis tilted: (sin a, 0, cos a)
            return RigidTransform(R, [-s_m * math.sin(a), 0.0, -s_m * math.cos(a)])
        if self.shape == "curved":
            th = s_m / self.radius_m
            r = self.radius_m
            # C = (−r, 0, 0); centre line p(θ) = C + r (cos θ, 0, −sin θ); up-tangent
            # (sin θ, 0, cos θ) · … ; the frame turns by +θ about y.
            p = np.array([-r + r * math.cos(th), 0.0, -r * math.sin(th)])
            return RigidTransform(RotationMatrix.MakeYRotation(th), p)
        raise ValueError(f"unknown peg shape {self.shape!r}")

    @property
    def channel_length_m(self) -> float:
        """Length of the peg's shank along the centre line [m]."""
        if self.shape == "curved":
            return self.radius_m * self.arc_rad
        return self.length_m

    def peg_boxes(self) -> list[Box]:
        """The shank's boxes in P (the head is a cylinder, see ``head_pose``)."""
        w = self.peg_width_m
        if self.shape != "curved":
            L = self.channel_length_m
            return [Box((w, w, L), self._axis_frame(L / 2))]
        n = self.peg_pieces
        dth = self.arc_rad / n
        chord = 2 * self.radius_m * math.sin(dth / 2) * 1.02
        return [Box((w, w, chord), self._chord_frame((i + 0.5) * dth)) for i in range(n)]

    def _chord_frame(self, th: float, offset_m: float = 0.0) -> RigidTransform:
        """Frame at angle θ of the arc, shifted ``offset_m`` radially outward (away from C)."""
        X = self._axis_frame(th * self.radius_m)
        # Radial outward direction at θ (from C): (cos θ, 0, −sin θ) = the frame's x axis.
        p = X.translation() + offset_m * X.rotation().col(0)
        return RigidTransform(X.rotation(), p)

    def head_pose(self) -> RigidTransform:
        """Pose in P of the head cylinder (axis z, length ``head_length_m``)."""
        return RigidTransform([0.0, 0.0, self.head_length_m / 2])

    # ------------------------------------------------------------------ hole geometry
    def hole_boxes(self) -> list[Box]:
        """The hole's wall pieces (rigid boxes) in H."""
        c, t = self.channel_width_m, self.wall_m
        off = c / 2 + t / 2
        boxes: list[Box] = []
        if self.shape != "curved":
            L = self.channel_length_m + self.bottom_gap_m
            X = self._axis_frame(L / 2)
            R = X.rotation()
            for axis, size in ((0, (t, c + 2 * t, L)), (1, (c, t, L))):
                for sign in (-1.0, 1.0):
                    p = X.translation() + sign * off * R.col(axis)
                    boxes.append(Box(size, RigidTransform(R, p)))
            end = self._axis_frame(L + t / 2)
            boxes.append(Box((c + 2 * t, c + 2 * t, t), end))
            return boxes
        n = self.arc_pieces
        dth = self.arc_rad / n
        r = self.radius_m
        for i in range(n):  # inner and outer curved walls
            th = (i + 0.5) * dth
            for sign in (-1.0, 1.0):
                rr = r + sign * off
                chord = 2 * (rr + t / 2) * math.tan(dth / 2) + 0.0005
                boxes.append(Box((t, c, chord), self._chord_frame(th, sign * off)))
        m = max(1, n // 2)  # flat side walls (y = ±off), annular sector in boxes
        dth = self.arc_rad / m
        span = c + 4 * t
        for i in range(m):
            th = (i + 0.5) * dth
            chord = 2 * (r + span / 2) * math.tan(dth / 2) + 0.0005
            X = self._chord_frame(th)
            for sign in (-1.0, 1.0):
                p = X.translation() + sign * off * X.rotation().col(1)
                boxes.append(Box((span, t, chord), RigidTransform(X.rotation(), p)))
        end_th = self.arc_rad + (self.bottom_gap_m + t / 2) / r
        boxes.append(Box((c + 2 * t, c + 2 * t, t), self._chord_frame(end_th)))
        return boxes

    def depth_m(self) -> float:
        """Depth of the hole's lowest wall corner below the mouth [m]."""
        z = [corner_points(b.size, b.X)[:, 2].min() for b in self.hole_boxes()]
        return float(-min(z))

    # ------------------------------------------------------------------ extraction path
    def peg_pose_on_path(self, s: float) -> RigidTransform:
        """X_HP at path parameter ``s`` ∈ [0, 1] (0: seated; 1: extracted and lifted).

        The first ``_along`` of the path follows the channel, the rest lifts vertically.
        """
        s = float(np.clip(s, 0.0, 1.0))
        along = self._along_fraction()
        u = min(s / along, 1.0)
        lift = max(0.0, (s - along) / (1.0 - along)) * self.lift_m
        L = self.channel_length_m
        if self.shape == "vertical":
            X = RigidTransform([0.0, 0.0, u * L])
        elif self.shape == "slanted":
            a = self.slant_rad
            X = RigidTransform([u * L * math.sin(a), 0.0, u * L * math.cos(a)])
        else:
            beta = u * self.arc_rad
            C = np.array([-self.radius_m, 0.0, 0.0])
            R = RotationMatrix.MakeYRotation(-beta)
            X = RigidTransform(R, C - R.multiply(C))
        return RigidTransform([0.0, 0.0, lift]) @ X

    def _along_fraction(self) -> float:
        L = self.channel_length_m
        return L / (L + self.lift_m)

    # ------------------------------------------------------------------ extraction test
    def lowest_shank_point_m(self, X_HP: RigidTransform) -> float:
        """Height in H of the shank's lowest corner [m] (≥ 0: out of the channel)."""
        z = [X_HP.multiply(corner_points(b.size, b.X).T)[2].min() for b in self.peg_boxes()]
        return float(min(z))


def corner_points(size: tuple[float, float, float], X: RigidTransform) -> np.ndarray:
    """The 8 corners (8, 3) of a box of ``size`` at pose ``X``."""
    half = 0.5 * np.asarray(size)
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    return X.multiply((signs * half).T).T


PEGS: dict[str, PegSpec] = {
    "vertical": PegSpec(name="vertical", shape="vertical", length_m=0.050),
    "slanted": PegSpec(name="slanted", shape="slanted", length_m=0.055, hole_x_m=0.18),
    "curved": PegSpec(name="curved", shape="curved"),
}


def peg_spec(name: str) -> PegSpec:
    """The spec of peg ``name`` (vertical, slanted, curved)."""
    if name not in PEGS:
        raise ValueError(f"unknown peg {name!r}; choose one of {list(PEGS)}")
    return PEGS[name]


def rpy_deg(X: RigidTransform) -> list[float]:
    """Roll, pitch, yaw of X's rotation [deg]."""
    return [math.degrees(v) for v in RollPitchYaw(X.rotation()).vector()]
