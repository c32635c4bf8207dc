"""Replay a trained model and render it: ``python -m sb3_dacmp.enjoy --model run.zip --gif replay.gif``.

The model may also be found the rl-zoo3 way, ``--folder logs --algo dualppo --env
SpaceManipulator-v0 [--exp-id N]`` (the latest experiment by default). Each episode runs on the
PyBullet env with the deterministic policy (``--stochastic`` samples), prints the per-step
errors and is written to a GIF (``replay.gif``; ``replay_1.gif``, ... for further episodes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import envs  # noqa: F401  (registers the ids)
from envs.space_manipulator import SpaceManipulatorEnv
from envs.space_manipulator.rendering import record_episode

from .demo import print_episode
from .evaluation import find_zoo_model, load_model, model_env_kwargs


def replay_policy(env, model, deterministic: bool = True, fallback=None):
    """The env and a ``policy(obs, info)`` for the model; a baseline trained on a single-agent view
    (``model.view_spec``) is replayed through the per-env wrapper of the same view (the tests hold
    the two equal step by step). ``fallback``: an :class:`sb3_dacmp.experts.fallback.OptimiserFallback`
    (or its keywords) that takes over the episodes its gate flags, as in evaluation."""
    from envs.wrappers import JointAgentWrapper, ManipulatorOnlyWrapper

    spec = getattr(model, "view_spec", None)
    residual = getattr(model, "residual_config", None)
    if fallback is not None and spec is not None:
        raise ValueError("the optimiser fallback replaces both agents' actions of a dual-agent model; this model acts on a "
                         f"single-agent view ({spec['layout']})")
    if (residual is not None or fallback is not None) and spec is None:  # as in evaluation: its prior's action added
        import numpy as np

        from .evaluation import ModelActor

        actor = ModelActor(model, 1, deterministic, fallback=fallback)

        def policy(obs, info):
            if int(info["step"]) == 0:  # the reset info: a new episode
                actor.reset(0, info)
            return actor({a: np.asarray(v)[None] for a, v in obs.items()}, [info])[0]

        return env, policy
    if spec is None:
        return env, lambda obs, info: model.predict(obs, deterministic=deterministic)[0]
    if spec["layout"] == "joint":
        env = JointAgentWrapper(env)
        agent = "joint"
    else:
        bus = spec["bus"]
        if isinstance(bus, str):
            bus = {"class": bus, "kwargs": {}}
        if bus is None or bus == "zero" or bus == {"class": "zero", "kwargs": {}}:
            controller = None
        elif bus["class"] in ("sb3_dacmp.experts.PIDExpert", "sb3_dacmp.experts.pid.PIDExpert"):
            from .experts.pid import AttitudePID

            controller = AttitudePID(**dict(bus.get("kwargs") or {}))
        else:
            raise ValueError(f"the model's bus controller {bus['class']!r} has no per-env form to replay with")
        env = ManipulatorOnlyWrapper(env, base_controller=controller)
        agent = "manipulator"
    if spec["flat"]:
        return env, lambda obs, info: model.predict(obs, deterministic=deterministic)[0]
    return env, lambda obs, info: model.predict({agent: obs}, deterministic=deterministic)[0][agent]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.enjoy", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, help="a saved model (.zip), or 'reference': the shipped reference policy")
    parser.add_argument("--folder", type=Path, help="an rl-zoo3 log folder (with --algo, --env)")
    parser.add_argument("--algo", default="dualppo")
    parser.add_argument("--env", default="SpaceManipulator-v0")
    parser.add_argument("--exp-id", type=int, default=None, help="experiment number (default: the latest)")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=50, help="episode length (default 50; the paper's figure 6 uses 100)")
    parser.add_argument("--gif", type=Path, default=Path("replay.gif"))
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    parser.add_argument("--fallback-gate", type=float, default=None, metavar="RAD",
                        help="the episodes whose goal's straight path would turn the bus by RAD or more are planned by the "
                             "trajectory optimiser, as in evaluate --fallback-gate")
    args = parser.parse_args(argv)
    if (args.model is None) == (args.folder is None):
        parser.error("give exactly one of --model or --folder")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    try:
        path = args.model if args.model is not None else find_zoo_model(args.folder, args.algo, args.env, args.exp_id)
        model = load_model(path)
        env = SpaceManipulatorEnv(render_mode="rgb_array", episode_steps=args.steps, **model_env_kwargs(model))
    except ValueError as e:
        parser.error(str(e))
    try:
        env, policy = replay_policy(env, model, deterministic=not args.stochastic,
                                    fallback=None if args.fallback_gate is None else {"gate": args.fallback_gate})
    except ValueError as e:
        parser.error(str(e))
    for n in range(args.episodes):
        gif = args.gif if n == 0 else args.gif.with_name(f"{args.gif.stem}_{n}{args.gif.suffix}")
        infos = record_episode(env, policy, gif, seed=args.seed + n)
        print(f"episode {n} (seed {args.seed + n}) of {path}")
        print_episode(infos)
        print(f"wrote {gif}")
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
