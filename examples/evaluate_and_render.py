"""Load a trained model, evaluate it with the paper's metrics and render an episode to a GIF.

    python examples/evaluate_and_render.py dacmp_quickstart.zip --episodes 1000 --gif dacmp.gif
"""

import argparse

from envs.space_manipulator import SpaceManipulatorEnv
from envs.space_manipulator.rendering import record_episode
from sb3_dacmp import DualPPO
from sb3_dacmp.enjoy import replay_policy
from sb3_dacmp.evaluation import evaluate_model, format_table, model_env_kwargs

parser = argparse.ArgumentParser()
parser.add_argument("model")
parser.add_argument("--episodes", type=int, default=1000)
parser.add_argument("--n-envs", type=int, default=2, help="parallel PyBullet envs (subprocesses)")
parser.add_argument("--gif", default="dacmp.gif")
args = parser.parse_args()

model = DualPPO.load(args.model, device="cpu")  # no env needed to predict
result = evaluate_model(model, args.episodes, seed=0, n_envs=args.n_envs, env_kwargs={"backend": "pybullet"})
print(format_table(result, f"{args.model} over {args.episodes} episodes (PyBullet)"))

# the env the model was trained on (its observation options, goal choice), and its actions as the
# replay command takes them (a residual model's prior added, a baseline's single-agent view)
env, policy = replay_policy(SpaceManipulatorEnv(render_mode="rgb_array", **model_env_kwargs(model)), model)
infos = record_episode(env, policy, args.gif, seed=0)
m = infos[-1]["episode_metrics"]
print(f"rendered {len(infos) - 1} steps to {args.gif}: success={bool(m['success'])}, final e_pos {infos[-1]['e_pos']:.3f} m")
env.close()
