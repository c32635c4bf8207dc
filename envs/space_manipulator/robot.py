"""PyBullet simulation of the free-floating spacecraft–UR5 multibody.

One :class:`SpaceRobotSim` owns one PyBullet client (no global PyBullet state), holds the model
of ``model.py`` loaded as a single multibody whose floating base is the bus, and advances it by
control steps made of physics substeps:

* zero gravity, all damping removed, sleeping disabled (a slowly drifting bus must keep drifting);
* inertias taken from the URDF (``URDF_USE_INERTIA_FROM_FILE``);
* joints driven by PyBullet velocity motors. ``actuation="kinematic"`` (default) gives the motors
  100x the UR5 effort limits so that the commanded joint velocities are realised (the paper's
  "kinematic velocity control"); ``actuation="ur5"`` uses the UR5's own limits
  (150, 150, 150, 28, 28, 28) N m, with which the heavy joints lag behind their commands;
* the bus torque is applied in the bus frame on every substep (PyBullet clears external forces
  after each ``stepSimulation``);
* self-collision (arm–arm, arm–bus, arm–panels) is simulated and reported; only parent–child
  link pairs, which touch at their joints by construction, are excluded.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from . import model
from .kinematics import quat_to_matrix


@contextlib.contextmanager
def _silence_stdout():
    """Silence C-level stdout and stderr (PyBullet prints its build time on import)."""
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:  # pragma: no cover - no standard streams at all
        yield
        return
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        try:  # flush C stdio buffers while the streams still point to /dev/null
            ctypes.CDLL(None).fflush(None)
        except (OSError, AttributeError):  # pragma: no cover - no libc symbol
            pass
        for fd, target in zip(saved, (1, 2)):
            os.dup2(fd, target)
            os.close(fd)


with _silence_stdout():
    import pybullet
    from pybullet_utils import bullet_client

ACTUATIONS = ("kinematic", "ur5")
# 1 ms substeps: measured on this model (random +-2 rad/s commands, 50 steps), PyBullet's
# spurious angular momentum grows linearly with the substep: max 0.06-0.14 N m s at 1/240 s,
# 0.03-0.07 at 1/480 s, 0.015-0.034 at 1/1000 s. Only the last meets the 0.05 N m s bound.
DEFAULT_PHYSICS_DT = 1.0 / 1000.0
KINEMATIC_FORCE_FACTOR = 100.0

# Index of the PyBullet links: -1 is the bus, 0 the UR5 base (fixed), 1..6 the arm links.
BUS_LINK = -1
UR5_BASE_LINK = 0
ARM_LINKS = tuple(range(1, 7))
TOOL0_LINK = 7  # the massless flange link (DH frame 6), fixed to wrist_3_link
LINK_LABELS = {-1: "bus", 0: "ur5_base", **{i + 1: n for i, n in enumerate(model.LINK_NAMES)}}


class SpaceRobotSim:
    """The spacecraft–UR5 multibody in its own PyBullet client.

    :param physics_dt: physics substep (s); the control step must be a whole multiple of it
    :param control_dt: control step (s)
    :param actuation: ``"kinematic"`` or ``"ur5"`` (see module docstring)
    """

    def __init__(self, physics_dt: float = DEFAULT_PHYSICS_DT, control_dt: float = 0.1, actuation: str = "kinematic"):
        if not (isinstance(physics_dt, (int, float)) and 0 < physics_dt <= control_dt):
            raise ValueError(f"physics_dt must be in (0, control_dt={control_dt}] s, got {physics_dt!r}")
        n_sub = control_dt / physics_dt
        if abs(n_sub - round(n_sub)) > 1e-6:
            raise ValueError(
                f"physics_dt must divide the control step {control_dt} s into a whole number of "
                f"substeps, got {physics_dt!r} ({n_sub:.4f} substeps)"
            )
        if actuation not in ACTUATIONS:
            raise ValueError(f"actuation must be one of {ACTUATIONS}, got {actuation!r}")
        self.physics_dt = float(physics_dt)
        self.control_dt = float(control_dt)
        self.n_substeps = int(round(n_sub))
        self.actuation = actuation
        limits = np.array(model.UR5_EFFORT_LIMITS)
        self.motor_forces = limits * (KINEMATIC_FORCE_FACTOR if actuation == "kinematic" else 1.0)

        with _silence_stdout():
            self.client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        self._cid = self.client._client  # the physics client id, for the direct calls in step()
        self._load()

    # ---------------------------------------------------------------------------------------
    def _load(self) -> None:
        c = self.client
        c.resetSimulation()
        c.setGravity(0, 0, 0)
        c.setTimeStep(self.physics_dt)
        c.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
        flags = (
            pybullet.URDF_USE_INERTIA_FROM_FILE
            | pybullet.URDF_USE_SELF_COLLISION
            | pybullet.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
        )
        with _silence_stdout():
            self.body = c.loadURDF(str(model.URDF_PATH), [0, 0, 0], [0, 0, 0, 1], useFixedBase=False, flags=flags)
        for link in (BUS_LINK, UR5_BASE_LINK) + ARM_LINKS:
            c.changeDynamics(
                self.body,
                link,
                linearDamping=0.0,
                angularDamping=0.0,
                jointDamping=0.0,
                lateralFriction=0.0,
                activationState=pybullet.ACTIVATION_STATE_DISABLE_SLEEPING,
            )
        self.joint_indices = list(ARM_LINKS)  # PyBullet joint j connects link j to its parent
        self._step_contacts = None  # contact pairs seen during the last control step
        # Turn off the default position-hold motors on the joints; we command velocity below.
        c.setJointMotorControlArray(self.body, self.joint_indices, pybullet.VELOCITY_CONTROL, forces=[0.0] * 6)

    def set_bus_mass_scale(self, scale: float) -> None:
        """Scale the bus mass and inertia together (robustness scenario: bus mass variation)."""
        self.client.changeDynamics(
            self.body,
            BUS_LINK,
            mass=model.BUS_MASS * scale,
            localInertiaDiagonal=[v * scale for v in model.BUS_INERTIA],
        )

    def reset(self, joint_angles: Sequence[float]) -> None:
        """Bus at the origin of the inertial frame at rest, arm at ``joint_angles`` at rest."""
        c = self.client
        c.resetBasePositionAndOrientation(self.body, [0, 0, 0], [0, 0, 0, 1])
        c.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0])
        for j, q in zip(self.joint_indices, joint_angles):
            c.resetJointState(self.body, j, float(q), 0.0)
        self._step_contacts = None

    def set_pose(self, bus_pos: Sequence[float], bus_quat: Sequence[float], joint_angles: Sequence[float]) -> None:
        """Place the system at a configuration, at rest (to draw another backend's state)."""
        c = self.client
        self._step_contacts = None
        c.resetBasePositionAndOrientation(self.body, list(map(float, bus_pos)), list(map(float, bus_quat)))
        c.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0])
        for j, q in zip(self.joint_indices, joint_angles):
            c.resetJointState(self.body, j, float(q), 0.0)

    # ---------------------------------------------------------------------------------------
    def step(self, joint_velocities: np.ndarray, bus_torques: np.ndarray) -> np.ndarray:
        """Advance one control step.

        :param joint_velocities: commanded joint velocities (6,), rad/s, held for the step
        :param bus_torques: bus-frame torque (3,) held for the step, or one torque per substep
            (n_substeps, 3), N m
        :return: mean joint torque applied by the motors over the step (6,), N m
        """
        c = self.client
        c.setJointMotorControlArray(
            self.body,
            self.joint_indices,
            pybullet.VELOCITY_CONTROL,
            targetVelocities=[float(v) for v in joint_velocities],
            forces=self.motor_forces.tolist(),
        )
        torques = np.broadcast_to(np.asarray(bus_torques, dtype=float), (self.n_substeps, 3))
        push = torques.any(axis=1).tolist()
        tau = torques.tolist()
        # The substep loop calls pybullet's functions directly with the client id (the client
        # wrapper builds a partial on every attribute access, a tenth of an evaluation's time).
        cid, body, joints = self._cid, self.body, self.joint_indices
        step_sim, joint_states, contact_points = pybullet.stepSimulation, pybullet.getJointStates, pybullet.getContactPoints
        applied = [0.0] * 6
        touched = set()
        for k in range(self.n_substeps):
            if push[k]:
                pybullet.applyExternalTorque(body, BUS_LINK, tau[k], pybullet.LINK_FRAME, physicsClientId=cid)
            step_sim(physicsClientId=cid)
            for j, st in enumerate(joint_states(body, joints, physicsClientId=cid)):
                applied[j] += st[3]
            # Every substep's contacts count: a link can pass a thin panel within one step.
            for cp in contact_points(body, body, physicsClientId=cid):
                if cp[8] <= 0.0:
                    touched.add((cp[3], cp[4]) if cp[3] <= cp[4] else (cp[4], cp[3]))
        self._step_contacts = sorted({(LINK_LABELS[a], LINK_LABELS[b]) for a, b in touched})
        return np.array(applied) / self.n_substeps

    # ---------------------------------------------------------------------------------------
    def joint_state(self) -> Tuple[np.ndarray, np.ndarray]:
        states = self.client.getJointStates(self.body, self.joint_indices)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def bus_state(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Bus position, quaternion (x, y, z, w), linear and angular velocity, inertial frame."""
        pos, quat = self.client.getBasePositionAndOrientation(self.body)
        lin, ang = self.client.getBaseVelocity(self.body)
        return np.array(pos), np.array(quat), np.array(lin), np.array(ang)

    def flange_pose(self) -> Tuple[np.ndarray, np.ndarray]:
        """End-effector (tool0) position and rotation matrix in the inertial frame."""
        s = self.client.getLinkState(self.body, TOOL0_LINK, computeForwardKinematics=1)
        return np.array(s[4]), quat_to_matrix(np.array(s[5]))

    def link_states(self) -> Dict[str, np.ndarray]:
        """Centre-of-mass position, inertial-frame rotation and velocities of every body.

        Order: bus, ur5_base, link 1..6 (matching ``model.link_inertials()``).
        """
        pos, quat, lin, ang = self.bus_state()
        rows = [(pos, quat, lin, ang)]
        for s in self.client.getLinkStates(self.body, (UR5_BASE_LINK,) + ARM_LINKS, computeLinkVelocity=1):
            rows.append((np.array(s[0]), np.array(s[1]), np.array(s[6]), np.array(s[7])))
        return {
            "com": np.array([r[0] for r in rows]),
            "rot": quat_to_matrix(np.array([r[1] for r in rows])),
            "lin_vel": np.array([r[2] for r in rows]),
            "ang_vel": np.array([r[3] for r in rows]),
        }

    # ---------------------------------------------------------------------------------------
    def contacts(self, refresh: bool = False) -> List[Tuple[str, str]]:
        """Distinct pairs of links in contact (penetration or touch), by link name.

        After ``step``: the pairs in contact at any substep of that control step.
        ``refresh=True`` runs collision detection on the current state instead (for
        configurations set by hand).
        """
        if refresh or self._step_contacts is None:
            self.client.performCollisionDetection()
            return self._contact_pairs()
        return list(self._step_contacts)

    def _contact_pairs(self) -> List[Tuple[str, str]]:
        pairs = set()
        for cp in self.client.getContactPoints(self.body, self.body):
            if cp[8] <= 0.0:
                a, b = sorted((cp[3], cp[4]))
                pairs.add((LINK_LABELS[a], LINK_LABELS[b]))
        return sorted(pairs)

    def in_collision_at(self, joint_angles: Sequence[float]) -> bool:
        """Whether the arm at ``joint_angles`` collides under the current bus pose.

        The joint state is restored afterwards (positions and velocities).
        """
        q0, dq0 = self.joint_state()
        c = self.client
        for j, q in zip(self.joint_indices, joint_angles):
            c.resetJointState(self.body, j, float(q), 0.0)
        hit = bool(self.contacts(refresh=True))
        for j, q, dq in zip(self.joint_indices, q0, dq0):
            c.resetJointState(self.body, j, float(q), float(dq))
        return hit

    # ---------------------------------------------------------------------------------------
    def dynamics_info(self, link: int) -> Tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """Mass, local inertia diagonal, inertial position and orientation as PyBullet holds them."""
        d = self.client.getDynamicsInfo(self.body, link)
        return d[0], np.array(d[2]), np.array(d[3]), np.array(d[4])

    def render(self, width: int = 320, height: int = 240, target: Optional[Sequence[float]] = None) -> np.ndarray:
        """RGB image (height, width, 3) from PyBullet's software renderer (works headless)."""
        c = self.client
        look_at = list(target) if target is not None else [0.0, -0.4, 0.9]
        view = c.computeViewMatrixFromYawPitchRoll(look_at, 3.2, 50.0, -25.0, 0.0, 2)
        proj = c.computeProjectionMatrixFOV(50.0, width / height, 0.05, 20.0)
        img = c.getCameraImage(width, height, view, proj, renderer=pybullet.ER_TINY_RENDERER)
        rgba = np.reshape(np.asarray(img[2], dtype=np.uint8), (height, width, 4))
        return rgba[..., :3].copy()

    def add_marker(self, pos: Sequence[float], rot: np.ndarray) -> int:
        """A visual-only axis marker (no collision, no mass) for pictures of the target pose."""
        c = self.client
        shape = c.createVisualShape(pybullet.GEOM_SPHERE, radius=0.03, rgbaColor=[1, 0.1, 0.1, 0.8])
        return c.createMultiBody(baseMass=0, baseVisualShapeIndex=shape, basePosition=list(pos))

    def move_marker(self, marker: int, pos: Sequence[float]) -> None:
        self.client.resetBasePositionAndOrientation(marker, list(pos), [0, 0, 0, 1])

    def close(self) -> None:
        if getattr(self, "client", None) is not None:
            try:
                self.client.disconnect()
            except pybullet.error:  # pragma: no cover - already gone
                pass
            self.client = None

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


class PyBulletBackend:
    """``num_envs`` independent :class:`SpaceRobotSim` (one PyBullet client each), batched.

    The reference backend: full rigid-body dynamics with contacts, both actuation modes, and
    rendering. See ``core.py`` for the backend interface.
    """

    name = "pybullet"
    vectorized = False

    def __init__(self, num_envs: int = 1, physics_dt: float = DEFAULT_PHYSICS_DT, control_dt: float = 0.1, actuation: str = "kinematic"):
        self.sims = [SpaceRobotSim(physics_dt=physics_dt, control_dt=control_dt, actuation=actuation) for _ in range(num_envs)]
        self.num_envs = num_envs
        self.control_dt = control_dt
        self.n_substeps = self.sims[0].n_substeps

    def reset(self, i: int, q0: np.ndarray) -> None:
        self.sims[i].reset(q0)

    def set_bus_mass_scale(self, i: int, scale: float) -> None:
        self.sims[i].set_bus_mass_scale(scale)

    def in_collision(self, env_indices: np.ndarray, q: np.ndarray) -> np.ndarray:
        return np.array([self.sims[i].in_collision_at(qq) for i, qq in zip(env_indices, q)], dtype=bool)

    def step(self, qdot: np.ndarray, torques: np.ndarray) -> np.ndarray:
        return np.stack([sim.step(qdot[i], torques[i]) for i, sim in enumerate(self.sims)])

    def state(self) -> Dict[str, np.ndarray]:
        rows = []
        for sim in self.sims:
            q, qdot = sim.joint_state()
            pos, quat, _, ang = sim.bus_state()
            ee_pos, ee_rot = sim.flange_pose()
            rows.append((q, qdot, pos, quat, ang, ee_pos, ee_rot))
        keys = ("q", "qdot", "bus_pos", "bus_quat", "bus_ang_vel", "ee_pos", "ee_rot")
        return {k: np.stack([r[n] for r in rows]) for n, k in enumerate(keys)}

    def contacts(self) -> List[List[Tuple[str, str]]]:
        return [sim.contacts() for sim in self.sims]

    def close(self) -> None:
        for sim in self.sims:
            sim.close()
