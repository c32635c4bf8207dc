"""Speed, side by side in one run: ``python -m benchmarks.speed [--quick]``.

Prints (1) env steps/s of the PyBullet env (default 1 ms physics) and of the batched momentum
backend at batch 1, 16, 64, 256 (random actions, resets included), with the ratio to PyBullet,
and beside it the backend without contacts (the share of the time that contacts cost);
(2) expert planning time per episode (RRT*+PID reset: IK, straight check / RRT*) with the
PyBullet and the geometry collision checker; (3) a profile of full DualPPO training iterations
of the paper's size (C = 80 000 transitions from 64 envs, minibatch 8 000, 9 epochs, paper
networks, TESG guidance with the RRT*+PID expert) split into simulation, policy inference,
expert, hindsight relabelling and gradient steps (during the first 15 updates, when guidance and
relabelling are both on, i.e. the most expensive ones); and the projected wall-clock of a
paper-scale run (150 iterations = 12 M steps, guidance for 15 and relabelling for 70 of them). ``--quick`` shrinks every count (a smoke test).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from envs.space_manipulator import SpaceManipulatorEnv
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv


def pybullet_rate(steps: int) -> float:
    env = SpaceManipulatorEnv()
    env.action_space.seed(0)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        if env.step(env.action_space.sample())[3]:
            env.reset()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def batched_rate(batch: int, steps: int, contacts: bool = True, engine: str = "numba") -> float:
    venv = SpaceManipulatorVecEnv(batch)
    venv.core.backend.contacts_enabled = contacts  # False: the old pass-through model, for the cost of contacts
    venv.core.backend.engine = engine  # "numpy": the reference implementation
    venv.seed(0)
    venv.reset()
    rng = np.random.default_rng(0)
    n = max(50, steps // batch)
    acts = [{"manipulator": rng.uniform(-1, 1, (batch, 6)), "base": rng.uniform(-1, 1, (batch, 3))} for _ in range(n)]
    t0 = time.perf_counter()
    for a in acts:
        venv.step(a)
    return n * batch / (time.perf_counter() - t0)


def planning_time(checker: str, episodes: int) -> tuple:
    from sb3_dacmp.experts import paper_prior

    env = SpaceManipulatorEnv(backend="momentum")
    expert = paper_prior(1, checker=checker)
    times = []
    for k in range(episodes):
        _, info = env.reset(seed=k)
        t0 = time.perf_counter()
        expert.reset(0, info)
        times.append(time.perf_counter() - t0)
    expert.close()
    return float(np.median(times)), float(np.percentile(times, 95))


def training_profile(iterations: int, n_envs: int, n_steps: int, batch_size: int):
    """Mean timings of ``iterations`` DualPPO iterations, and the model (for :func:`gemm_floor`)."""
    from sb3_dacmp import DualPPO

    venv = SpaceManipulatorVecEnv(n_envs)
    model = DualPPO(
        "DualAgentPolicy", venv, n_steps=n_steps, batch_size=batch_size, n_epochs=9,
        expert={"class": "sb3_dacmp.experts.paper_prior", "kwargs": {"checker": "geometry"}}, seed=0,
    )
    rows = []
    t_start = time.perf_counter()
    for _ in range(iterations):
        t0 = time.perf_counter()
        model.learn(n_steps * n_envs, reset_num_timesteps=False)
        total = time.perf_counter() - t0
        rows.append(dict(model.timings, total_s=total))
    elapsed = time.perf_counter() - t_start
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    mean["elapsed_s"] = elapsed
    return mean, model


def gemm_floor(model, minibatch: dict, steps: dict, repeats: int = 3) -> dict:
    """The matrix products alone of ``steps[agent]`` gradient steps per agent at ``minibatch[agent]``
    (what the update really ran: with relabelled episodes in the data, minibatches are larger
    than ``batch_size``, or more of them, depending on ``her_minibatches``): for every
    Linear layer of the agent's actor and critic, the forward product and the two of its backward
    pass (input and weight gradients), timed with the same torch and threads (no activations,
    loss or optimizer). Returns the FLOPs per update and the seconds (best of ``repeats``): what
    no CPU implementation of these networks can go below on this machine."""
    import torch as th
    from torch import nn

    flops, best = 0.0, 0.0
    layers = {}
    for agent in model.policy.agents:
        shapes = [(m.in_features, m.out_features) for m in model.policy.policies[agent].modules() if isinstance(m, nn.Linear)]
        layers[agent] = shapes
        k = int(steps[agent])
        mb = int(minibatch[agent])
        flops += 3 * 2 * mb * sum(i * o for i, o in shapes) * k
        data = [(th.randn(mb, i), th.randn(i, o), th.randn(mb, o)) for i, o in shapes]
        t_agent = float("inf")
        with th.no_grad():
            for _ in range(repeats):
                t0 = time.perf_counter()
                for x, w, g in data:
                    for _ in range(max(1, k // 10)):  # a tenth of the steps, scaled below
                        x @ w, g @ w.T, x.T @ g
                t_agent = min(t_agent, (time.perf_counter() - t0) * k / max(1, k // 10))
        best += t_agent
    return {"flops": flops, "seconds": best, "layers": layers, "steps": dict(steps), "minibatch": dict(minibatch)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small counts (smoke test)")
    parser.add_argument("--iterations", type=int, default=2, help="DualPPO iterations to profile")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the env-speed table (medians)")
    args = parser.parse_args(argv)
    q = args.quick
    steps = 300 if q else 3000
    pb = pybullet_rate(steps // 3 if q else 1500)
    batched_rate(1, 50)  # loads (or, on the first run after install, compiles) the kernels
    rounds = 1 if q else args.rounds
    print(f"env steps/s (random actions, resets included; median of {rounds} interleaved rounds, PyBullet measured "
          "in every round); momentum backend with contacts unless marked")
    print(f"{'env':<34}{'steps/s':>10}{'x PyBullet':>12}")
    pbs = [pb]
    rows = []
    for b in (1, 16, 64, 256):
        runs = {"compiled": [], "numpy": [], "off": []}
        for k in range(rounds):  # interleaved, so that a slow spell of the machine hits all three
            runs["compiled"].append(batched_rate(b, steps * 4))
            runs["off"].append(batched_rate(b, steps * 4, contacts=False))
            if k == 0:  # the reference engine once: its ratio is not a floor, and it is slow
                runs["numpy"].append(batched_rate(b, steps, engine="numpy"))
        pbs.append(pybullet_rate(steps // 6))
        rows.append((b, {k: float(np.median(v)) for k, v in runs.items()}))
    pb = float(np.median(pbs))
    print(f"{'PyBullet, 1 ms physics':<34}{pb:>10.0f}{1.0:>12.1f}   (median of {len(pbs)} runs: {min(pbs):.0f}-{max(pbs):.0f})")
    for b, r in rows:
        print(f"{'momentum compiled, batch ' + str(b):<34}{r['compiled']:>10.0f}{r['compiled'] / pb:>12.1f}")
        print(f"{'momentum NumPy, batch ' + str(b):<34}{r['numpy']:>10.0f}{r['numpy'] / pb:>12.1f}   "
              f"(compiled / NumPy {r['compiled'] / r['numpy']:.1f}x)")
        print(f"{'compiled, no contacts, batch ' + str(b):<34}{r['off']:>10.0f}{r['off'] / pb:>12.1f}   "
              f"(contacts cost {1 - r['compiled'] / r['off']:.0%})")
    print()
    for checker in ("pybullet", "geometry"):
        med, p95 = planning_time(checker, 20 if q else 200)
        print(f"expert planning per episode ({checker} checker): median {med * 1000:.1f} ms, p95 {p95 * 1000:.1f} ms")
    print()
    n_envs, n_steps, batch = (8, 50, 200) if q else (64, 1250, 8000)
    prof, model = training_profile(1 if q else args.iterations, n_envs, n_steps, batch)
    c = n_envs * n_steps
    # gradient steps per agent, as run (K = 9 C / N = 90 at the paper's size, more for the agent
    # whose relabelled episodes join its data)
    k = {a: prof[f"gradient_steps_{a}"] for a in model.policy.agents}
    mb = {a: prof[f"minibatch_{a}"] for a in model.policy.agents}
    floor = gemm_floor(model, mb, k, repeats=1 if q else 3)
    steps_text = ", ".join(f"{a} {v:.0f} x {mb[a]:.0f}" for a, v in k.items())
    print(f"DualPPO iteration, C = {c} transitions ({n_envs} envs x {n_steps} steps), minibatch {batch}, 9 epochs:")
    relabel = prof.get("rollout_relabel_s", 0.0)
    other = prof["total_s"] - prof["rollout_env_s"] - prof["rollout_inference_s"] - prof["rollout_expert_s"] - prof["update_s"] - relabel
    for label, key in (("simulation (env.step)", "rollout_env_s"), ("policy inference", "rollout_inference_s"),
                       ("expert (plans + actions)", "rollout_expert_s"), ("gradient steps (both agents)", "update_s")):
        print(f"  {label:<30}{prof[key]:>8.1f} s  ({prof[key] / prof['total_s']:.0%})")
    print(f"  {'relabelling (not in gradient)':<30}{relabel:>8.1f} s  ({relabel / prof['total_s']:.0%})")
    print(f"  {'other (buffers, logging)':<30}{other:>8.1f} s  ({other / prof['total_s']:.0%})")
    print(f"  {'total per iteration':<30}{prof['total_s']:>8.1f} s")
    paper_iters = 2.4e5 * 50 / c
    print(f"upper bound of a paper-scale run ({paper_iters:.0f} iterations, 12 M steps, all at this cost): "
          f"{paper_iters * prof['total_s'] / 60:.0f} min")
    sim_rate = rows[2][1]["compiled"]  # batch 64 with contacts, measured above
    print(f"floor on this CPU: the gradient steps' matrix products alone ({floor['flops'] / 1e12:.2f} TFLOP per "
          f"iteration, gradient steps x minibatch {steps_text}) take {floor['seconds']:.1f} s ({floor['flops'] / floor['seconds'] / 1e9:.0f} "
          f"GFLOP/s; the gradient steps above run at {floor['seconds'] / prof['update_s']:.0%} of that rate); with the "
          f"simulation at the compiled batch-64 rate ({c / sim_rate:.1f} s per iteration) a paper-scale run cannot "
          f"take less than {paper_iters * (floor['seconds'] + c / sim_rate) / 60:.0f} min here, before inference, "
          "expert and relabelling")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
