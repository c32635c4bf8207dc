"""Contacts, both backends side by side: ``python -m benchmarks.contacts [--episodes 40]``.

(1) The issue's case: command (0, 1, -1, 0, 0, 0) for 20 steps from the home pose (seed 0), then
10 steps at rest: the shoulder-lift angle where each backend holds the arm, and the largest
joint and bus-attitude differences. (2) Random colliding episodes: random commands held for 5
steps (0.5 s), zero bus torque, episode ``seed`` reset with ``seed``; the share of steps on which
the contact flags agree, joints are within 0.1 rad and the attitude within 0.01 rad, for the
momentum backend with contacts and, as the control, without (``contacts=False``).
"""

from __future__ import annotations

import argparse

import numpy as np

from envs.space_manipulator import SpaceManipulatorEnv
from envs.space_manipulator.kinematics import quat_to_matrix, rotation_angle


def side_by_side(actions, seed: int, contacts: bool) -> np.ndarray:
    pb, mm = SpaceManipulatorEnv(backend="pybullet"), SpaceManipulatorEnv(backend="momentum")
    mm.core.backend.contacts_enabled = contacts
    pb.reset(seed=seed)
    mm.reset(seed=seed)
    rows = []
    for a in actions:
        act = {"manipulator": a, "base": np.zeros(3)}
        i1, i2 = pb.step(act)[-1], mm.step(act)[-1]
        rows.append((
            np.abs(i1["joint_angles"] - i2["joint_angles"]).max(),
            rotation_angle(quat_to_matrix(i1["base_quat"]).T @ quat_to_matrix(i2["base_quat"])),
            i1["collision"], i2["collision"], i1["joint_angles"][1], i2["joint_angles"][1],
        ))
    pb.close()
    mm.close()
    return np.array(rows, float)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40)
    args = parser.parse_args(argv)
    push = [np.array([0.0, 1.0, -1.0, 0.0, 0.0, 0.0])] * 20 + [np.zeros(6)] * 10
    print("pressing the upper arm onto the bus (seed 0, 20 + 10 steps):")
    for contacts in (True, False):
        r = side_by_side(push, 0, contacts)
        print(f"  momentum backend, contacts={contacts!s:<5}: shoulder-lift {r[-1, 5]:.3f} rad (PyBullet {r[-1, 4]:.3f}), "
              f"max joint diff {r[:, 0].max():.3f} rad, max attitude diff {r[:, 1].max():.4f} rad, "
              f"flags agree {(r[:, 2] == r[:, 3]).mean():.1%}")
    print(f"random colliding episodes ({args.episodes}, commands held 0.5 s):")
    for contacts in (True, False):
        rows = []
        for seed in range(args.episodes):
            rng = np.random.default_rng(seed)
            rows.append(side_by_side(np.repeat(rng.uniform(-1, 1, (10, 6)), 5, 0), seed, contacts))
        a = np.concatenate(rows)
        print(f"  contacts={contacts!s:<5}: steps in contact (PyBullet) {a[:, 2].mean():.1%}, flags agree {(a[:, 2] == a[:, 3]).mean():.1%}, "
              f"joints within 0.1 rad {(a[:, 0] < 0.1).mean():.1%}, attitude within 0.01 rad {(a[:, 1] < 0.01).mean():.1%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
