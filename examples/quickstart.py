"""Train DACMP and evaluate it: the README's usage snippet as a script.

    python examples/quickstart.py --timesteps 160000     # two paper-size updates, a few minutes on 2 cores

The paper trains 1.2e7 steps (150 updates); the learning benchmark (README) shows what a budget buys.
"""

import argparse

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO
from sb3_dacmp.evaluation import evaluate_model, format_table

parser = argparse.ArgumentParser()
parser.add_argument("--timesteps", type=int, default=160_000)
parser.add_argument("--n-envs", type=int, default=64)
parser.add_argument("--n-steps", type=int, default=1250, help="steps per env per update (64 x 1250 = the paper's C)")
parser.add_argument("--batch-size", type=int, default=8000)
parser.add_argument("--eval-episodes", type=int, default=100)
parser.add_argument("--save", default="dacmp_quickstart.zip")
args = parser.parse_args()

env = SpaceManipulatorVecEnv(num_envs=args.n_envs)  # batched momentum physics, Dict obs/actions per agent
model = DualPPO(
    "DualAgentPolicy",
    env,
    n_steps=args.n_steps,
    batch_size=args.batch_size,
    guidance="tesg",  # timestep-level expert switching
    expert={"class": "sb3_dacmp.experts.paper_prior", "kwargs": {"checker": "geometry"}},  # RRT* + PID
    tensorboard_log="runs/quickstart",
    seed=0,
    verbose=1,
)
model.learn(total_timesteps=args.timesteps, progress_bar=True)
model.save(args.save)

# one action dict per observation ...
obs = env.reset()
actions, _ = model.predict(obs, deterministic=True)  # a list of {"manipulator": (6,), "base": (3,)}
# ... and the paper's metrics on the PyBullet env
result = evaluate_model(model, args.eval_episodes, seed=1, env_kwargs={"backend": "pybullet"})
print(format_table(result, f"DualPPO after {model.num_timesteps} steps, {args.eval_episodes} episodes"))
