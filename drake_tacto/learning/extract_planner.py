"""Scripted extraction along the channel: the demonstrator that stands in for a person.

The planner knows the channel (the peg spec and the hole pose, optionally with an error) and
picks, at every step, the discrete move whose commanded pose comes closest to a pose a little
ahead on the extraction path. Poses are compared through the peg they would hold: the largest
distance between three points of the peg (the shank's deep end, the mouth point, the head's
centre) in the two poses, so that a pitch about the end effector that swings the deep end
against a wall costs what it should. An imperfect demonstrator adds an error to its idea of the hole's position and presses
a wrong key now and then (``wrong_key_prob``), like the thesis' human examples.

``straight_pull_actions`` is the naive alternative: pull straight up, whatever the channel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform

from drake_tacto.learning.extract_motion import (
    ACTIONS,
    EndEffectorTarget,
    MotionConfig,
    action_index,
    apply_action,
    target_from_pose,
)
from drake_tacto.learning.extract_pegs import PegSpec


@dataclass
class PlannerConfig:
    """Settings of the scripted demonstrator."""

    wrong_key_prob: float = 0.0
    """Probability of pressing a random other key at a step."""
    hole_error_m: float = 0.0
    """Std of the error in the planner's idea of the hole's horizontal position [m]."""
    lookahead_steps: float = 1.5
    """How far ahead on the path the planner aims, in linear steps."""


class ChannelPlanner:
    """Greedy path follower over the discrete moves (see the module docstring).

    Args:
        spec: the peg.
        X_WH: the hole pose the planner believes [m].
        grasp: the commanded end-effector target at the start (peg seated).
        p_WJ: a point on the arm's joint-1 axis [m].
        motion: the move sizes.
        config: planner settings.
        rng: random source for the wrong keys.
    """

    def __init__(self, spec: PegSpec, X_WH: RigidTransform, grasp: EndEffectorTarget,
                 p_WJ: np.ndarray, motion: MotionConfig, config: PlannerConfig,
                 rng: np.random.Generator) -> None:
        self.spec, self.p_WJ, self.motion, self.config, self.rng = spec, p_WJ, motion, config, rng
        X_WH_true = X_WH
        if config.hole_error_m > 0:
            err = np.zeros(3)
            err[:2] = rng.normal(0.0, config.hole_error_m, 2)
            X_WH = RigidTransform(X_WH.rotation(), X_WH.translation() + err)
        self.X_WH = X_WH
        X_PE = X_WH_true.inverse() @ grasp.pose(p_WJ)
        self._X_EP = X_PE.inverse()
        deep = spec.peg_boxes()[-1]
        tip = deep.X.multiply([0.0, 0.0, -deep.size[2] / 2])
        self._points_P = np.array([tip, np.zeros(3), spec.head_pose().translation()]).T
        self._s = np.linspace(0.0, 1.0, 241)
        # Path poses as reachable targets (the heading follows the position), as peg points.
        targets = [target_from_pose(X_WH @ spec.peg_pose_on_path(s) @ X_PE, p_WJ)
                   for s in self._s]
        self._path_points = np.array([self._peg_points(t) for t in targets])  # (n, 3, 3)
        length = np.sum(np.max(np.linalg.norm(np.diff(self._path_points, axis=0), axis=1),
                               axis=1))
        self._ds = config.lookahead_steps * motion.step_m / max(length, 1e-9)

    def _peg_points(self, target: EndEffectorTarget) -> np.ndarray:
        """The three peg points (3, 3) [m] in W if the hand were at ``target``."""
        return (target.pose(self.p_WJ) @ self._X_EP).multiply(self._points_P)

    def _cost(self, target: EndEffectorTarget, i: np.ndarray | int) -> np.ndarray:
        d = self._path_points[i] - self._peg_points(target)
        return np.max(np.linalg.norm(d, axis=-2), axis=-1)

    def progress(self, target: EndEffectorTarget) -> float:
        """Path parameter s ∈ [0, 1] of the path pose closest to ``target``."""
        return float(self._s[int(np.argmin(self._cost(target, np.arange(len(self._s)))))])

    def best_action(self, target: EndEffectorTarget) -> int:
        """The move whose result comes closest to the point a little ahead on the path."""
        s_aim = min(1.0, self.progress(target) + self._ds)
        i = int(np.argmin(np.abs(self._s - s_aim)))
        costs = [float(self._cost(apply_action(target, a, self.p_WJ, self.motion), i))
                 for a in range(len(ACTIONS))]
        return int(np.argmin(costs))

    def choose(self, target: EndEffectorTarget) -> int:
        """``best_action``, or a random other key with probability ``wrong_key_prob``."""
        best = self.best_action(target)
        if self.config.wrong_key_prob > 0 and self.rng.random() < self.config.wrong_key_prob:
            others = [a for a in range(len(ACTIONS)) if a != best]
            return int(self.rng.choice(others))
        return best


def straight_pull_actions(n_steps: int) -> list[int]:
    """``n_steps`` times z+: a vertical pull that ignores the channel."""
    return [action_index("z+")] * int(n_steps)
