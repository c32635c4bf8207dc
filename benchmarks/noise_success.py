"""How much exploration noise a trained policy's episodes survive: ``python -m benchmarks.noise_success``.

Evaluates one trained model with its stochastic policy while each agent's σ (the Gaussian's
standard deviation, state-independent in SB3) is set to a list of values, on the momentum backend
(the training physics), and reports ASR and the errors per σ beside the deterministic policy.
The question it answers: at which σ do the training rollouts, which ASR measures as 0.000 in
every update of the committed runs, start to meet the success thresholds — that is, how much of the
completion reward the stochastic rollouts can ever see.
"""

from __future__ import annotations

import argparse
import json
import math

import torch as th

from sb3_dacmp import DualPPO
from sb3_dacmp.evaluate import evaluate_model
from sb3_dacmp.reference import reference_model_path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="reference", help="a DualPPO .zip, or 'reference' (the shipped model)")
    parser.add_argument("--sigmas", default="0.01,0.03,0.1,0.2,0.37",
                        help="comma-separated σ values (> 0) applied to the agents of --agents")
    parser.add_argument("--agents", default="manipulator", choices=["manipulator", "base", "both"],
                        help="whose σ is set; the others keep their trained σ")
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--seed", type=int, default=777)
    parser.add_argument("--json", default=None, help="write the table here as JSON")
    args = parser.parse_args(argv)
    try:
        sigmas = [float(x) for x in args.sigmas.split(",")]
    except ValueError:
        parser.error(f"--sigmas must be comma-separated numbers, got {args.sigmas!r}")
    if not sigmas or any(not (s > 0 and math.isfinite(s)) for s in sigmas):
        parser.error(f"--sigmas must hold finite values > 0, got {args.sigmas!r}")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    path = reference_model_path() if args.model == "reference" else args.model
    model = DualPPO.load(path, device="cpu")
    names = ["manipulator", "base"] if args.agents == "both" else [args.agents]
    trained = {a: model.policy.policies[a].log_std.detach().clone() for a in model.policy.policies}
    kw = dict(seed=args.seed, n_envs=min(64, args.episodes), env_kwargs={"backend": "momentum"}, shield=False)
    rows = []

    def record(label, res):
        row = {"sigma": label, **{k: res[k] for k in ("ASR", "APE", "AOE", "ABAE", "collision_rate")}}
        rows.append(row)
        print(f"{label:>14}  ASR {row['ASR']:.3f}  APE {row['APE']:.4f}  AOE {row['AOE']:.4f}  "
              f"ABAE {row['ABAE']:.4f}  collisions {row['collision_rate']:.3f}", flush=True)

    record("deterministic", evaluate_model(model, args.episodes, deterministic=True, **kw))
    record("trained σ", evaluate_model(model, args.episodes, deterministic=False, **kw))
    for s in sigmas:
        model.set_sigma(s, names)
        record(f"σ = {s:g}", evaluate_model(model, args.episodes, deterministic=False, **kw))
        with th.no_grad():
            for a, v in trained.items():
                model.policy.policies[a].log_std.copy_(v)
    trained_sigma = {a: [round(float(x), 4) for x in v.exp()] for a, v in trained.items()}
    print("trained σ per agent:", trained_sigma)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"model": str(args.model), "agents": args.agents, "episodes": args.episodes, "seed": args.seed,
                       "trained_sigma": trained_sigma, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
