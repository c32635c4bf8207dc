"""The batched env against the PyBullet env, interleaved in one run:
``python -m benchmarks.env_ratio [--rounds 5] [--batch 64]``.

Random actions, resets included (one per 50-step episode), the default physics of each: each
round measures the PyBullet env's steps/s and then the batched momentum env's (compiled kernels,
contacts on) at ``--batch``; prints every round's ratio and the median, so a slow spell of the
machine hits both sides of each ratio.
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks.speed import batched_rate, pybullet_rate


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--pybullet-steps", type=int, default=1500)
    parser.add_argument("--batched-steps", type=int, default=32_000)
    args = parser.parse_args(argv)
    batched_rate(args.batch, 200)  # loads (or compiles, after an install) the kernels
    ratios = []
    for r in range(args.rounds):
        pb = pybullet_rate(args.pybullet_steps)
        bt = batched_rate(args.batch, args.batched_steps)
        ratios.append(bt / pb)
        print(f"round {r + 1}: PyBullet {pb:.0f} steps/s, batched x{args.batch} {bt:.0f} steps/s, ratio {bt / pb:.1f}", flush=True)
    print(f"median ratio over {args.rounds} rounds: {np.median(ratios):.1f} (range {min(ratios):.1f}-{max(ratios):.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
