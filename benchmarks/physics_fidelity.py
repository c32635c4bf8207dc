"""Physics fidelity versus the physics step: ``python -m benchmarks.physics_fidelity [--episodes 10]``.

For random +-2 rad/s joint-velocity episodes (50 steps, zero bus torque, from the home
configuration; episodes that collide are skipped and counted), prints per physics step the
largest angular momentum of the system during the episode, the largest drift of the system
centre of mass (both computed from link states and the model's inertias, not read from
PyBullet), and the final bus attitude difference to a 0.5 ms reference run.
"""

from __future__ import annotations

import argparse

import numpy as np

from envs.space_manipulator import SpaceManipulatorEnv
from envs.space_manipulator.kinematics import quat_to_matrix, rotation_angle
from envs.space_manipulator.momentum import system_momentum


def episode(seed: int, physics_dt: float):
    env = SpaceManipulatorEnv(physics_dt=physics_dt)
    env.reset(seed=0)
    rng = np.random.default_rng(seed)
    s = env.sim.link_states()
    c0 = system_momentum(s["com"], s["rot"], s["lin_vel"], s["ang_vel"])[0]
    l_max, drift, collided = 0.0, 0.0, False
    for _ in range(50):
        _, _, _, _, info = env.step({"manipulator": rng.uniform(-1, 1, 6), "base": np.zeros(3)})
        s = env.sim.link_states()
        c, _, l = system_momentum(s["com"], s["rot"], s["lin_vel"], s["ang_vel"])
        l_max, drift = max(l_max, np.linalg.norm(l)), max(drift, np.linalg.norm(c - c0))
        collided |= info["collision"]
    env.close()
    return l_max, drift, info["base_quat"], collided


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10, help="random command sequences (seeds 0..N-1)")
    args = parser.parse_args(argv)
    steps = (1 / 240, 1 / 500, 1 / 1000)
    ref = {s: episode(s, 5e-4) for s in range(args.episodes)}
    seeds = [s for s in ref if not ref[s][3]]
    print(f"{len(seeds)} of {args.episodes} random episodes collision-free; figures: max over them (median)")
    print(f"{'physics step':>12} {'max |L| [N m s]':>18} {'CoM drift [mm]':>16} {'attitude vs 0.5 ms [rad]':>26}")
    for dt in steps:
        rows = [episode(s, dt) for s in seeds]
        l = np.array([r[0] for r in rows])
        d = np.array([r[1] for r in rows]) * 1000
        a = np.array([rotation_angle(quat_to_matrix(r[2]).T @ quat_to_matrix(ref[s][2])) for r, s in zip(rows, seeds)])
        print(
            f"{dt * 1000:>9.3g} ms {l.max():>10.4f} ({np.median(l):.4f}) {d.max():>8.2f} ({np.median(d):.2f})"
            f" {a.max():>15.5f} ({np.median(a):.5f})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
