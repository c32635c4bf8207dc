"""One PPO gradient step of the paper's manipulator networks, eager against the matrix products
alone and (``--compile``) against ``torch.compile``, side by side in one run:
``python -m benchmarks.grad_step [--threads N] [--minibatch 8000] [--compile]``.

The step is DualPPO's: evaluate_actions of an SB3 ActorCriticPolicy (41-D observation, 6-D action,
actor and critic (256, 256, 128), Tanh), the clipped surrogate, the value loss, backward,
gradient-norm clipping and Adam. "matmul only" runs the same layer products forward and backward
through autograd with no activations, loss or optimizer: what is left between the two is the
cost of everything but the matrix products.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy

OBS, ACT, ARCH = 41, 6, [256, 256, 128]


def _policy() -> ActorCriticPolicy:
    th.manual_seed(0)
    ob = spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
    ac = spaces.Box(-1.0, 1.0, (ACT,), np.float32)
    return ActorCriticPolicy(ob, ac, lambda _: 2e-4, net_arch=ARCH, activation_fn=th.nn.Tanh)


def _time(fn, n: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=th.get_num_threads(), help="torch threads")
    parser.add_argument("--minibatch", type=int, default=8000)
    parser.add_argument("--steps", type=int, default=20, help="timed steps per variant")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile(evaluate_actions)")
    args = parser.parse_args(argv)
    if args.threads < 1 or args.minibatch < 1 or args.steps < 1:
        parser.error("--threads, --minibatch and --steps must be positive integers")
    th.set_num_threads(args.threads)
    b = args.minibatch
    g = th.Generator().manual_seed(0)
    obs, act = th.randn(b, OBS, generator=g), th.randn(b, ACT, generator=g)
    adv, old_lp, ret = th.randn(b, generator=g), th.randn(b, generator=g), th.randn(b, generator=g)

    def ppo_step(policy, evaluate, opt):
        values, log_prob, entropy = evaluate(obs, act)
        ratio = th.exp(log_prob - old_lp)
        pg = -th.min(adv * ratio, adv * th.clamp(ratio, 0.8, 1.2)).mean()
        loss = pg - 0.0 * entropy.mean() + 0.5 * th.nn.functional.mse_loss(ret, values.flatten())
        opt.zero_grad()
        loss.backward()
        th.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
        opt.step()

    rows = []
    p = _policy()
    opt = th.optim.Adam(p.parameters(), lr=2e-4, eps=1e-5)
    rows.append(("eager (SB3 evaluate_actions)", _time(lambda: ppo_step(p, p.evaluate_actions, opt), args.steps)))

    dims = [OBS] + ARCH
    nets = [[th.randn(i, o, requires_grad=True) for i, o in zip(dims, dims[1:] + [out])] for out in (ACT, 1)]

    def products():
        for ws in nets:
            x = obs
            for w in ws:
                x = x @ w
            x.sum().backward()
    rows.append(("matmul only (fwd + bwd)", _time(products, args.steps)))
    if args.compile:
        pc = _policy()
        optc = th.optim.Adam(pc.parameters(), lr=2e-4, eps=1e-5)
        compiled = th.compile(pc.evaluate_actions)
        t0 = time.perf_counter()
        ppo_step(pc, compiled, optc)
        print(f"torch.compile: first step (compilation) {time.perf_counter() - t0:.1f} s")
        rows.append(("torch.compile(evaluate_actions)", _time(lambda: ppo_step(pc, compiled, optc), args.steps)))
    print(f"one manipulator gradient step, minibatch {b}, {args.threads} torch thread(s), mean of {args.steps}:")
    base = rows[0][1]
    for name, t in rows:
        print(f"  {name:<34}{t * 1000:>8.1f} ms   ({t / base:.2f} x eager)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
