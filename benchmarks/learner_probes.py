"""Two diagnostics of a trained DualPPO model on the momentum backend (README, "Why the
reference's episodes fail"):

``python -m benchmarks.learner_probes base-rate [--model M] [--envs 32] [--steps 200]``
    Is the bus angular rate, which the paper's 15-D base state leaves out, recoverable from that
    state? Runs the deterministic policy, collects (base observation, bus angular rate) pairs
    and reports the held-out R² per axis of a linear fit and of a small MLP (Tanh 128-128) fitted
    on 80 % of the pairs; also with the manipulator's observation added.

``python -m benchmarks.learner_probes grad-norms [--model M] [--envs 16] [--steps 100]``
    One rollout with the model's own σ and one pass over it as a single minibatch: each agent's
    actor and critic gradient norms before the clip (``train/<agent>/<group>_grad_norm``) and
    value losses, against ``max_grad_norm``. The model is not saved.

``python -m benchmarks.learner_probes joint-stops [--model M] [--envs 256]``
    One 50-step episode per env with the deterministic policy: which joints end their episode
    pushing into a joint stop (the last step's command cut by it), the success rate of those
    episodes against the others, and how far the joint's angle in the target's IK solution (the
    one the env checks reachability with) lies from the stop it pushes; and the success rate by
    how far that IK solution lies from the start in joint space and by the initial orientation
    error. ``--model rrt`` runs the paper's prior (RRT*+PID) on the same episodes instead. ``--wrist-stops RAD``
    (diagnostic, not the paper's arm): the same episodes with the wrists' stops at +-RAD.

``python -m benchmarks.learner_probes base-swap [--model M] [--envs 256]``
    Which agent sets the bus attitude at the end? The same 50-step episodes (one per env,
    deterministic policy) with each arm (the model's agent, the RRT* prior) paired with each bus
    controller (the model's base agent, the attitude PID, no torque): per pair ASR, ABAE, the
    collision rate and the failures by the bus attitude alone. If the PID with the model's arm
    fails as often on the attitude as the base agent does, the arm's path, not the base agent,
    is what a better learner has to change.
"""

from __future__ import annotations

import argparse
from typing import Dict

import numpy as np
import torch as th

DEFAULT_MODEL = "benchmarks/results/checkpoints/ft_ref_control.zip"


def _r2(features: np.ndarray, target: np.ndarray, mlp: bool, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(features))
    tr, te = idx[: len(idx) * 4 // 5], idx[len(idx) * 4 // 5 :]
    mu, sd = features[tr].mean(0), features[tr].std(0) + 1e-8
    f = (features - mu) / sd
    if mlp:
        th.manual_seed(seed)
        scale = target[tr].std(0)
        ft, yt = th.tensor(f, dtype=th.float32), th.tensor(target / scale, dtype=th.float32)
        net = th.nn.Sequential(th.nn.Linear(f.shape[1], 128), th.nn.Tanh(), th.nn.Linear(128, 128), th.nn.Tanh(),
                               th.nn.Linear(128, target.shape[1]))
        opt = th.optim.Adam(net.parameters(), 1e-3)
        for _ in range(300):
            for b in np.array_split(rng.permutation(tr), 20):
                opt.zero_grad()
                ((net(ft[b]) - yt[b]) ** 2).mean().backward()
                opt.step()
        with th.no_grad():
            pred = net(ft[te]).numpy() * scale
    else:
        a = np.c_[f, np.ones(len(f))]
        pred = a[te] @ np.linalg.lstsq(a[tr], target[tr], rcond=None)[0]
    return 1.0 - ((pred - target[te]) ** 2).sum(0) / ((target[te] - target[te].mean(0)) ** 2).sum(0)


def base_rate(model_path: str, n_envs: int, steps: int, seed: int = 1) -> Dict[str, np.ndarray]:
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO

    from sb3_dacmp.evaluate import model_env_kwargs

    model = DualPPO.load(model_path, device="cpu")
    venv = SpaceManipulatorVecEnv(n_envs, **model_env_kwargs(model))
    venv.seed(seed)
    obs = venv.reset()
    base, arm, rate = [], [], []
    for _ in range(steps):
        act, _ = model.predict(obs, deterministic=True)
        obs, _, _, infos = venv.step(act)
        base.append(obs["base"])
        arm.append(obs["manipulator"])
        rate.append(np.stack([i["base_ang_vel"] for i in infos]))
    base, arm, rate = np.concatenate(base), np.concatenate(arm), np.concatenate(rate)
    both = np.c_[base, arm]
    return {"pairs": np.array(len(base)), "linear, base state": _r2(base, rate, False), "MLP, base state": _r2(base, rate, True),
            "linear, both states": _r2(both, rate, False), "MLP, both states": _r2(both, rate, True)}


def grad_norms(model_path: str, n_envs: int, steps: int) -> Dict[str, float]:
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO

    venv = SpaceManipulatorVecEnv(n_envs)
    # SB3's load applies these before building the buffers, then loads the weights
    model = DualPPO.load(model_path, env=venv, device="cpu", n_steps=steps, batch_size=steps * n_envs, her_updates=0)
    model.gradient_steps, model.n_epochs = None, 1  # one pass, one minibatch: the whole rollout
    _, callback = model._setup_learn(steps * n_envs, callback=None, reset_num_timesteps=False)
    model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=steps)
    model.train()
    logged = dict(model.logger.name_to_value)
    return {k.replace("train/", ""): v for k, v in logged.items() if k.endswith("grad_norm") or k.endswith("value_loss")}


def _joint_labels():
    from envs.space_manipulator.model import JOINT_NAMES

    return [n.removesuffix("_joint").replace("_", " ") for n in JOINT_NAMES]  # "wrist_1_joint" -> "wrist 1"


def stop_summary(limited_end: np.ndarray, success: np.ndarray) -> Dict[str, object]:
    """Counts from per-episode flags: ``limited_end`` (episodes, 6), the joints whose command the
    stop cut on the last step; ``success`` (episodes,)."""
    limited_end, success = np.asarray(limited_end, bool), np.asarray(success, bool)
    at = limited_end.any(1)
    return {"episodes": len(at), "ending at a stop": int(at.sum()),
            "per joint": {j: int(c) for j, c in zip(_joint_labels(), limited_end.sum(0)) if c},
            "success at a stop": float(success[at].mean()) if at.any() else float("nan"),
            "success elsewhere": float(success[~at].mean()) if (~at).any() else float("nan")}


def joint_stops(model_path: str, n_envs: int, seed: int = 1, wrist_stops: float | None = None) -> Dict[str, object]:
    """See the module docstring. ``wrist_stops``: a diagnostic departure from the paper's joint
    ranges — after the reset (so the targets, drawn and checked for reachability with the paper's
    ranges, are the same episodes), the wrists' stops are moved to +-``wrist_stops`` rad for the
    episode; the momentum backend's stops are the env core's clip, which reads them each step."""
    from envs.space_manipulator import model as arm

    kept = arm.JOINT_LIMITS.copy()
    try:
        return _joint_stops(model_path, n_envs, seed, wrist_stops)
    finally:
        arm.JOINT_LIMITS[:] = kept


def _joint_stops(model_path: str, n_envs: int, seed: int, wrist_stops: float | None) -> Dict[str, object]:
    from envs.space_manipulator import model as arm
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO

    from sb3_dacmp.evaluate import model_env_kwargs

    model = None if model_path == "rrt" else DualPPO.load(model_path, device="cpu")
    venv = SpaceManipulatorVecEnv(n_envs, **({} if model is None else model_env_kwargs(model)))  # the model's observation layout
    venv.seed(seed)
    obs = venv.reset()
    if model is None:  # the paper's prior (RRT* + PID) on the same episodes, for comparison
        from sb3_dacmp.experts import paper_prior

        expert = paper_prior(n_envs, checker="geometry")
        for i, info in enumerate(venv.reset_infos):
            expert.reset(i, info)
        infos = venv.reset_infos

        def policy(obs):
            proposal = expert.act(infos)
            return [{k: v[i] for k, v in proposal.items()} for i in range(n_envs)]
    else:
        def policy(obs):
            return model.predict(obs, deterministic=True)[0]
    goal = np.array([np.full(6, np.nan) if i["goal_joint_angles"] is None else i["goal_joint_angles"] for i in venv.reset_infos])
    move = np.abs(goal - np.stack([i["joint_angles"] for i in venv.reset_infos])).max(1)  # the IK goal's largest joint move
    if wrist_stops is not None:
        arm.JOINT_LIMITS[3:] = wrist_stops
    for _ in range(venv.core.episode_steps):
        obs, _, done, infos = venv.step(policy(obs))
    assert done.all()  # every env ran exactly one episode
    limited = np.stack([i["joint_limited"] for i in infos])
    q = np.stack([i["joint_angles"] for i in infos])
    out = stop_summary(limited, [i["episode_metrics"]["success"] for i in infos])
    stop = np.sign(q) * arm.JOINT_LIMITS  # the stop each joint is nearest
    gap = np.abs(goal - stop)[limited]  # IK goal's distance from the pushed stop, per (episode, joint)
    gap = gap[np.isfinite(gap)]
    out["IK goal's angle from the pushed stop [rad], median"] = float(np.median(gap)) if len(gap) else float("nan")
    out["... of which more than 1 rad away"] = int((gap > 1.0).sum())
    success = np.array([i["episode_metrics"]["success"] for i in infos], bool)
    out["(episodes, ASR) by the IK goal's largest joint move [rad]"] = move_bins(move, success)
    e_ori0 = np.array([i["e_ori"] for i in venv.reset_infos])
    out["(episodes, ASR) by the initial orientation error [rad]"] = move_bins(e_ori0, success, (1.0, 1.5, 2.0, 2.5))
    return out


BASE_CONTROLLERS = ("model", "pid", "none")
ARMS = ("model", "rrt")


def base_swap(model_path: str, n_envs: int, seed: int = 0) -> Dict[str, Dict[str, float]]:
    """Each (arm, bus controller) pair on the same episodes: ASR, ABAE, collision rate and the
    number of failures by the bus attitude alone (see the module docstring)."""
    from benchmarks.failures import classify
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp.evaluate import load_model, model_env_kwargs
    from sb3_dacmp.experts import PIDExpert, RRTStarArmExpert

    model = load_model(model_path)  # a path or "reference"
    out = {}
    for arm_name in ARMS:
        for base_name in BASE_CONTROLLERS:
            if arm_name == "rrt" and base_name == "none":
                continue  # not informative: the prior's arm without a bus controller
            venv = SpaceManipulatorVecEnv(n_envs, **model_env_kwargs(model))
            venv.seed(seed)  # the same episodes for every pair
            obs, infos = venv.reset(), venv.reset_infos
            arm = RRTStarArmExpert(n_envs, checker="geometry") if arm_name == "rrt" else None
            pid = PIDExpert(n_envs) if base_name == "pid" else None
            for expert in (e for e in (arm, pid) if e is not None):
                for i, info in enumerate(infos):
                    expert.reset(i, info)
            for _ in range(venv.core.episode_steps):
                act = model.predict(obs, deterministic=True)[0]  # one dict per env
                act = {k: np.stack([a[k] for a in act]) for k in ("manipulator", "base")}
                manip = arm.act(infos)["manipulator"] if arm is not None else act["manipulator"]
                base = pid.act(infos)["base"] if pid is not None else (
                    np.zeros((n_envs, 3)) if base_name == "none" else act["base"])
                obs, _, done, infos = venv.step([{"manipulator": manip[i], "base": base[i]} for i in range(n_envs)])
            assert done.all()  # every env ran exactly one episode
            m = [i["episode_metrics"] for i in infos]
            out[f"arm {arm_name}, bus {base_name}"] = {
                "ASR": float(np.mean([e["success"] for e in m])), "ABAE": float(np.mean([e["abae"] for e in m])),
                "collision rate": float(np.mean([e["collision"] for e in m])),
                "failures by the bus attitude alone": classify(m)["att"],  # the failure class of benchmarks.failures
            }
            venv.close()
            if arm is not None:
                arm.close()
    return out


def move_bins(move: np.ndarray, success: np.ndarray, edges=(1.0, 2.0, 3.0)) -> Dict[str, tuple]:
    """(episodes, success rate) per bin of ``move``: below the first edge, between edges, above the last."""
    bounds = (0.0, *edges, np.inf)
    out = {}
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        m = (move >= lo) & (move < hi)
        out[f"{lo:g}-{hi:g}"] = (int(m.sum()), round(float(success[m].mean()), 3) if m.any() else None)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.learner_probes", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="probe", required=True)
    for name, envs, steps in (("base-rate", 32, 200), ("grad-norms", 16, 100), ("joint-stops", 256, None),
                              ("base-swap", 256, None)):
        p = sub.add_parser(name)
        p.add_argument("--model", default=DEFAULT_MODEL, help="a saved DualPPO model" + (
            "; or rrt: the paper's prior (RRT*+PID) on the same episodes" if name == "joint-stops" else ""))
        p.add_argument("--envs", type=int, default=envs)
        if steps is not None:  # joint-stops and base-swap run one whole episode per env
            p.add_argument("--steps", type=int, default=steps)
        elif name == "joint-stops":
            p.add_argument("--wrist-stops", type=float, default=None, metavar="RAD",
                           help="diagnostic: the wrists' stops at +-RAD instead of the paper's +-pi, after the reset")
    args = parser.parse_args(argv)
    if args.envs < 1 or getattr(args, "steps", 2) < 2:
        parser.error(f"--envs must be >= 1 and --steps >= 2, got {args.envs} and {getattr(args, 'steps', None)}")
    th.set_num_threads(1)
    if args.probe == "joint-stops":
        if args.wrist_stops is not None and not (np.pi <= args.wrist_stops <= 4 * np.pi):
            parser.error(f"--wrist-stops must lie in [pi, 4 pi] rad (the paper's stop or wider), got {args.wrist_stops}")
        for k, v in joint_stops(args.model, args.envs, wrist_stops=args.wrist_stops).items():
            print(f"{k}: {round(v, 3) if isinstance(v, float) else v}")
    elif args.probe == "base-swap":
        for pair, res in base_swap(args.model, args.envs).items():
            print(f"{pair}: " + ", ".join(f"{k} {round(v, 4) if isinstance(v, float) else v}" for k, v in res.items()))
    elif args.probe == "base-rate":
        for k, v in base_rate(args.model, args.envs, args.steps).items():
            print(f"{k}: {np.round(v, 3)}" if np.ndim(v) else f"{k}: {int(v)}")
    else:
        res = grad_norms(args.model, args.envs, args.steps)
        for k in sorted(res):
            print(f"{k}: {res[k]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
