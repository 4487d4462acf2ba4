"""The Franka Panda: loading, inverse kinematics and position control in PyBullet.

Inverse kinematics runs on a *kinematic shadow*: a second PyBullet client holding only
the robot. Checking where a joint solution really puts the gripper needs the joints set
to that solution, and doing that on the simulated robot would teleport it; on the shadow
it costs nothing and leaves the simulation untouched, so a waypoint can be tested for
reachability before the robot moves at all.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as pb
import pybullet_data

PANDA_URDF = "franka_panda/panda.urdf"
ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
HAND_LINK = 8
FINGER_LINKS = (9, 10)
#: ``panda_grasptarget``: the point between the fingertips; waypoints place this link.
EE_LINK = 11
#: Torque limits from the URDF (N m): shoulder joints 87, wrist joints 12.
ARM_FORCES = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FINGER_OPEN = 0.04          # per finger, metres: 8 cm between the fingers
#: Squeeze of each finger when closed (N). Enough to lift the heaviest snack by friction.
FINGER_FORCE = 40.0
#: Gripper pointing down at (0.3, 0, 0.45): above the table but behind the placement
#: region, out of the overhead camera's view of the objects. Also the IK's rest pose,
#: which keeps solutions elbow-up and away from the joint limits.
HOME_JOINTS = (0.0, -0.825, 0.0, -2.469, 0.0, 1.644, 0.785)


@dataclass
class IkSolution:
    joints: np.ndarray
    position_error: float     # metres between the target and where the joints put the EE
    orientation_error: float  # radians


def quat_angle(q1, q2) -> float:
    """Angle (rad) between two unit quaternions (xyzw), sign-invariant."""
    dot = abs(float(np.dot(np.asarray(q1, float), np.asarray(q2, float))))
    return 2.0 * math.acos(min(1.0, dot))


class KinematicShadow:
    """A Panda alone in its own PyBullet client, for inverse kinematics.

    Created once per world and kept across resets (loading the URDF costs ~0.1 s).
    """

    def __init__(self, base_position=(0.0, 0.0, 0.0)):
        self.client = pb.connect(pb.DIRECT)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.client)
        self.body = pb.loadURDF(PANDA_URDF, base_position, useFixedBase=True,
                                physicsClientId=self.client)
        movable = [j for j in range(pb.getNumJoints(self.body, physicsClientId=self.client))
                   if pb.getJointInfo(self.body, j, physicsClientId=self.client)[2]
                   != pb.JOINT_FIXED]
        infos = [pb.getJointInfo(self.body, j, physicsClientId=self.client) for j in movable]
        self._lower = [i[8] for i in infos]
        self._upper = [i[9] for i in infos]
        self._ranges = [u - lo for lo, u in zip(self._lower, self._upper)]
        self._rest = list(HOME_JOINTS) + [FINGER_OPEN, FINGER_OPEN]

    def solve(self, position, orientation, seed_joints, iterations: int = 8,
              tolerance: float = 5e-4) -> IkSolution:
        """Joints that put the grasp point at ``position`` with ``orientation``.

        PyBullet's IK is one damped least-squares solve from the current joints; repeating
        it from its own answer converges to a precise solution, and the residual says
        whether the target is reachable at all.
        """
        self._set(seed_joints)
        target = np.asarray(position, float)
        joints = np.asarray(seed_joints, float)
        for _ in range(iterations):
            full = pb.calculateInverseKinematics(
                self.body, EE_LINK, target.tolist(), list(orientation),
                lowerLimits=self._lower, upperLimits=self._upper, jointRanges=self._ranges,
                restPoses=self._rest, maxNumIterations=50, residualThreshold=1e-5,
                physicsClientId=self.client)
            joints = np.clip(np.array(full[:7]), self._lower[:7], self._upper[:7])
            self._set(joints)
            reached, _ = self._ee()
            if np.linalg.norm(reached - target) < tolerance:
                break
        reached, reached_orn = self._ee()
        return IkSolution(joints=joints,
                          position_error=float(np.linalg.norm(reached - target)),
                          orientation_error=quat_angle(reached_orn, orientation))

    def _set(self, joints) -> None:
        for j, q in zip(ARM_JOINTS, joints):
            pb.resetJointState(self.body, j, float(q), physicsClientId=self.client)

    def _ee(self) -> tuple[np.ndarray, np.ndarray]:
        state = pb.getLinkState(self.body, EE_LINK, computeForwardKinematics=True,
                                physicsClientId=self.client)
        return np.array(state[4]), np.array(state[5])

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None


class Panda:
    """One Panda in a PyBullet client; IK on its :class:`KinematicShadow`."""

    def __init__(self, client: int, shadow: KinematicShadow, base_position=(0.0, 0.0, 0.0)):
        self.client = client
        self.shadow = shadow
        self.base_position = tuple(float(v) for v in base_position)
        # Cached graphics shapes: reloading the meshes at every reset is most of its cost.
        self.body = pb.loadURDF(PANDA_URDF, self.base_position, useFixedBase=True,
                                flags=pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
                                | pb.URDF_ENABLE_CACHED_GRAPHICS_SHAPES,
                                physicsClientId=client)
        for link in FINGER_LINKS:
            # Rubber-like fingertips: friction is what holds an object.
            pb.changeDynamics(self.body, link, lateralFriction=1.5, spinningFriction=0.01,
                              frictionAnchor=True, physicsClientId=client)
        self.gripper_open = True
        self.reset_home()

    def hide_arm(self) -> None:
        """Make the arm's links (base to wrist; not the hand and fingers) invisible.

        The CPU renderer spends about 80 % of a camera frame on the arm's meshes, and
        perception has no use for the arm's pixels (VoxPoser drops robot points too).
        The hand and fingers stay visible: they are the gripper's point cloud.
        """
        for link in range(-1, HAND_LINK):
            pb.changeVisualShape(self.body, link, rgbaColor=[0, 0, 0, 0],
                                 physicsClientId=self.client)

    # --- state -------------------------------------------------------------------
    def reset_home(self) -> None:
        for j, q in zip(ARM_JOINTS, HOME_JOINTS):
            pb.resetJointState(self.body, j, q, physicsClientId=self.client)
        for j in FINGER_JOINTS:
            pb.resetJointState(self.body, j, FINGER_OPEN, physicsClientId=self.client)
        self.command_arm(np.asarray(HOME_JOINTS))
        self.command_gripper(True)

    def joint_positions(self) -> np.ndarray:
        states = pb.getJointStates(self.body, ARM_JOINTS, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        state = pb.getLinkState(self.body, EE_LINK, computeForwardKinematics=True,
                                physicsClientId=self.client)
        return np.array(state[4]), np.array(state[5])

    def finger_opening(self) -> float:
        states = pb.getJointStates(self.body, FINGER_JOINTS, physicsClientId=self.client)
        return float(states[0][0] + states[1][0])

    # --- kinematics -----------------------------------------------------------------
    def solve_ik(self, position, orientation, seed_joints=None, iterations: int = 8,
                 tolerance: float = 5e-4) -> IkSolution:
        """IK on the shadow, seeded from ``seed_joints`` (default: the robot's joints)."""
        seed = self.joint_positions() if seed_joints is None else seed_joints
        return self.shadow.solve(position, orientation, seed, iterations, tolerance)

    # --- control ----------------------------------------------------------------------
    def command_arm(self, joints) -> None:
        pb.setJointMotorControlArray(
            self.body, ARM_JOINTS, pb.POSITION_CONTROL, targetPositions=[float(q) for q in joints],
            forces=ARM_FORCES, positionGains=[0.3] * 7, physicsClientId=self.client)

    def command_gripper(self, open_: bool) -> None:
        self.gripper_open = open_
        target = FINGER_OPEN if open_ else 0.0
        pb.setJointMotorControlArray(
            self.body, FINGER_JOINTS, pb.POSITION_CONTROL, targetPositions=[target, target],
            forces=[FINGER_FORCE, FINGER_FORCE], physicsClientId=self.client)
