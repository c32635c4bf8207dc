"""Matrix-product rates of torch and NumPy at the policy's shapes, side by side in one process:
``python -m benchmarks.gemm [--repeats 5]``.

What bounds a DualPPO update once the Python around it is gone is the networks' matrix products:
the rollout's forward passes (batch 64: one per env) and the gradient steps' (minibatch 8 000).
On CPU, torch multiplies fp32 matrices with the BLAS it was built with (the PyPI wheel: Intel
MKL) and NumPy with its own (the PyPI wheel: OpenBLAS). This prints, for the layer shapes of the
arm's actor (the widest network), the time and GFLOP/s of ``x @ W.T + b`` in torch (2 and 1
intra-op threads, under ``inference_mode``) and in NumPy, medians of ``--repeats`` rounds, and the
torch / NumPy time ratio. A ratio well above 1 says the CPU's BLAS in torch is what limits the
gradient steps (the same products in another library would cost that much less), not the code.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch as th

#: (batch, inputs, outputs): the arm's actor (observation ~60 wide, then 256, 256, 128) at the
#: rollout's batch of 64 envs and the gradient step's minibatch of 8 000 (zoo_configs/dualppo.yml)
SHAPES = [(64, 60, 256), (64, 256, 256), (64, 256, 128), (8000, 60, 256), (8000, 256, 256), (8000, 256, 128)]


def _time(fn, n: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def measure(batch: int, fan_in: int, fan_out: int, repeats: int):
    """Median seconds per product: torch with 2 threads, torch with 1 thread, NumPy."""
    gen = th.Generator().manual_seed(0)
    x = th.randn(batch, fan_in, generator=gen)
    lin = th.nn.Linear(fan_in, fan_out)
    xn, wn, bn = x.numpy(), lin.weight.detach().numpy().T.copy(), lin.bias.detach().numpy()
    n = 400 if batch <= 256 else 20
    before = th.get_num_threads()
    out = {"torch 2 threads": [], "torch 1 thread": [], "numpy": []}
    try:
        with th.inference_mode():
            for _ in range(repeats):
                for threads, key in ((2, "torch 2 threads"), (1, "torch 1 thread")):
                    th.set_num_threads(threads)
                    out[key].append(_time(lambda: lin(x), n))
                out["numpy"].append(_time(lambda: xn @ wn + bn, n))
    finally:
        th.set_num_threads(before)
    return {k: statistics.median(v) for k, v in out.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="rounds per shape (medians)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    blas = "mkl" if th.backends.mkl.is_available() else "not mkl"
    print(f"torch {th.__version__} (BLAS: {blas}), numpy {np.__version__}; us per product, GFLOP/s in brackets")
    for b, i, o in SHAPES:
        t = measure(b, i, o, args.repeats)
        flops = 2.0 * b * i * o
        cells = "  ".join(f"{k} {v * 1e6:8.1f} ({flops / v / 1e9:5.1f})" for k, v in t.items())
        print(f"{b:5d} x {i:3d} -> {o:3d}:  {cells}  torch(2)/numpy {t['torch 2 threads'] / t['numpy']:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
