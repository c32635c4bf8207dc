"""Two evaluations compared on the episodes they share: ``python -m sb3_dacmp.analysis.paired BASE.json VARIANT.json``.

Evaluation JSONs (``python -m sb3_dacmp.evaluate ... --json``) hold per-episode records. Under the
default episode scheme (``"env"``) they are ordered by env, then episode; env i is seeded with
``seed + i``, so episode j of env i is the same task in any evaluation with the same seed, env
count and scenario, whatever the number of episodes: they are matched by (env, episode). Under
``--episode-scheme index`` episode k is the same task for any env count: matched by k. This prints each metric on the shared episodes, the successes won
and lost, and the exact two-sided sign-test p-value of that split (McNemar's test without the
normal approximation): a paired comparison is far more sensitive than two independent rates.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Dict, List, Tuple


def _scheme(result: dict) -> str:
    return result["config"].get("episode_scheme", "env")  # evaluations made before the option: "env"


def _indexed(result: dict) -> Dict[Tuple[int, int], dict]:
    cfg = result["config"]
    n, episodes = int(cfg["n_envs"]), int(cfg["episodes"])
    if _scheme(result) == "index":  # episode k, whatever the env count
        if len(result["per_episode"]) != episodes:
            raise ValueError(f"{len(result['per_episode'])} per-episode records for {episodes} episodes")
        return {(0, k): r for k, r in enumerate(result["per_episode"])}
    quota = [episodes // n + (i < episodes % n) for i in range(n)]
    records, out, k = result["per_episode"], {}, 0
    if len(records) != episodes:
        raise ValueError(f"{len(records)} per-episode records for {episodes} episodes")
    for i, q in enumerate(quota):
        for j in range(q):
            out[(i, j)] = records[k]
            k += 1
    return out


def sign_test(won: int, lost: int) -> float:
    """Exact two-sided binomial p-value of ``won`` against ``lost`` under p = 1/2."""
    n = won + lost
    if n == 0:
        return 1.0
    k = min(won, lost)
    return min(1.0, 2.0 * sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n)


# keywords that change what an agent observes (and goal_choice, which goal configuration it and the
# prior are shown), not the episodes' targets or physics (the env tests hold such an env's
# episodes, its first 41 entries included, to the plain env's)
OBSERVATION_ONLY = ("observation", "goal_joint_obs", "bus_obs", "coupling_obs", "forecast_obs", "base_forecast_obs", "forecast_grad_obs",
                    "goal_choice")


def _env(result: dict) -> dict:
    """The env keywords that set the episodes, with the env's defaults filled in (the learning
    benchmark omits them)."""
    kw = {"backend": "pybullet", "episode_steps": 50, **(result["config"].get("env_kwargs") or {})}
    return {k: v for k, v in kw.items() if k not in OBSERVATION_ONLY}


def compare(base: dict, variant: dict) -> dict:
    if _scheme(base) != _scheme(variant):
        raise ValueError(f"the evaluations ran different episode schemes ({_scheme(base)} vs {_scheme(variant)}): no shared episodes")
    for key in ("seed",) + (("n_envs",) if _scheme(base) == "env" else ()):
        if base["config"][key] != variant["config"][key]:
            raise ValueError(f"the evaluations differ in {key} ({base['config'][key]} vs {variant['config'][key]}): no shared episodes")
    if _env(base) != _env(variant):
        raise ValueError("the evaluations ran different env keywords (scenario or backend): no shared episodes")
    a, b = _indexed(base), _indexed(variant)
    keys = sorted(set(a) & set(b))
    rows: Dict[str, List[float]] = {}
    for field in ("success", "safe_success", "collision", "ape", "aoe", "abae"):
        rows[field] = [sum(float(d[k][field]) for k in keys) / len(keys) for d in (a, b)]
    won = sum(1 for k in keys if b[k]["success"] and not a[k]["success"])
    lost = sum(1 for k in keys if a[k]["success"] and not b[k]["success"])
    return {"episodes": len(keys), "metrics": rows, "won": won, "lost": lost, "p_sign": sign_test(won, lost)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base", type=Path)
    parser.add_argument("variant", type=Path)
    args = parser.parse_args(argv)
    try:
        res = compare(json.loads(args.base.read_text()), json.loads(args.variant.read_text()))
    except (ValueError, KeyError) as e:
        parser.error(f"cannot pair these evaluations: {e}")
    print(f"{res['episodes']} shared episodes: {args.base.name} -> {args.variant.name}")
    for field, (x, y) in res["metrics"].items():
        print(f"  {field:<14}{x:>10.4f}{y:>10.4f}")
    print(f"  successes won {res['won']}, lost {res['lost']} (two-sided sign test p = {res['p_sign']:.3g})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
