"""DualPPO trains to the same weights as the commit the hashes were recorded on.

Held for a refactor of the algorithm's code that must not change its arithmetic: every shipped
zoo config (the residual default, the paper's, the from-scratch one, the baselines DualPPO trains)
and each option beyond them, at test size (4 envs, 10-step episodes, 16-unit networks, fp32),
three updates from seed 0. The recorded file holds a SHA-256 of each run's final parameters and
Adam moments, and 64 of its parameters.

On the CPU kind the hashes were recorded on (``torch.backends.cpu.get_cpu_capability()`` and the
torch and NumPy versions) the hash must match to the bit. Elsewhere the matrix kernels round
differently, so the check is the 64 parameters to 1e-4 — still a check of the same arithmetic.

Re-record only where the arithmetic is meant to change (say so in the commit):
``python -m tests.test_bit_identity --record``.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml

ROOT = Path(__file__).resolve().parents[1]
RECORD = ROOT / "tests" / "data" / "weight_hashes.json"
TINY_NET = [16, 16]
FAST = dict(n_steps=10, batch_size=20, n_epochs=1)
UPDATES = 3

# the zoo configs DualPPO trains (td3split.yml is TD3's)
ZOO = ("dualppo", "dualppo_paper", "dualppo_cc", "dacmp_wo_dual", "rtpc", "rtpc9d", "sappo")
_PRIOR = {"class": "sb3_dacmp.experts.paper_prior", "kwargs": {"checker": "geometry"}}
# options no shipped config uses, each on the paper's config
OPTIONS = {
    "linear": dict(guidance="linear"),
    "shield": dict(shield={"stop_distance": 0.3, "watch_distance": 0.6}),  # wide: it acts in 10-step episodes
    "bc": dict(bc_coef=0.5),
    "demos": dict(demo_coef=0.3, demo_decay=0.9),
    "costs": dict(cost_constraints={"attitude": {"limit": 0.0, "agents": "all", "lr": 0.5, "init": 0.1}}),
    "reward_scaling": dict(reward_scaling=True),
    "separate_clip": dict(grad_clip="separate", gradient_steps=3),
    "her_extra": dict(her_minibatches="extra"),
    "sigma": dict(sigma_schedule={"manipulator": {"start": 0.2, "end": 0.05, "updates": 2}}),
}


def _zoo_case(name: str):
    cfg = dict(yaml.safe_load((ROOT / "zoo_configs" / f"{name}.yml").read_text())["SpaceManipulator-v0"])
    for key in ("n_timesteps", "n_envs", "policy", "callback", "n_epochs", "gradient_steps"):
        cfg.pop(key, None)
    env_kwargs = cfg.pop("env_kwargs", {})
    wrappers = cfg.pop("vec_env_wrapper", [])
    policy_kwargs = eval(cfg.pop("policy_kwargs", "dict()"))  # the zoo's own form: a dict() expression
    policy_kwargs["net_arch"] = TINY_NET
    return env_kwargs, wrappers, dict(cfg, **FAST, policy_kwargs=policy_kwargs)


def _cases():
    out = {f"zoo:{n}": _zoo_case(n) for n in ZOO}
    env_kwargs, wrappers, paper = _zoo_case("dualppo_paper")
    for name, extra in OPTIONS.items():
        kw = dict(paper, **extra)
        if "gradient_steps" in extra:
            kw.pop("n_epochs")
        out[f"option:{name}"] = (env_kwargs, wrappers, kw)
    return out


def _demonstrations(venv):
    from sb3_dacmp.dual_ppo.demonstrations import collect_demonstrations
    from sb3_dacmp.experts import make_expert

    return collect_demonstrations(make_expert(_PRIOR, venv.num_envs), venv, episodes=4)


def train_case(name: str):
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from envs.wrappers import AgentView
    from sb3_dacmp import DualPPO

    env_kwargs, wrappers, kw = _cases()[name]
    venv = SpaceManipulatorVecEnv(4, episode_steps=10, **env_kwargs)  # seeded by the model's seed
    for spec in wrappers:
        (path, wkw), = spec.items()
        assert path == "envs.wrappers.AgentView", path
        venv = AgentView(venv, **wkw)
    kw = dict(kw, train_precision="fp32", seed=0)
    if "k_g" in kw or kw.get("guidance") in ("tesg", "linear"):
        kw["k_g"] = 2  # guidance ends within the run
    if "demo_coef" in kw:
        demo_env = SpaceManipulatorVecEnv(4, episode_steps=10, **env_kwargs)
        demo_env.seed(1)
        kw["demonstrations"] = _demonstrations(demo_env)
    model = DualPPO("DualAgentPolicy", venv, **kw)
    model.learn(UPDATES * kw["n_steps"] * venv.num_envs)
    return model


def fingerprint_of(model) -> dict:
    h = hashlib.sha256()
    params = []
    for key, v in sorted(model.policy.state_dict().items()):
        a = v.detach().cpu().numpy()
        h.update(key.encode())
        h.update(np.ascontiguousarray(a).tobytes())
        if v.dtype.is_floating_point and v.requires_grad is not None:
            params.append(a.reshape(-1).astype(np.float64))
    for agent in model.agents:
        for s in model.policy.policies[agent].optimizer.state_dict()["state"].values():
            for k in sorted(s):
                h.update(np.ascontiguousarray(s[k].cpu().numpy()).tobytes())
    flat = np.concatenate(params)
    pick = np.linspace(0, len(flat) - 1, 64).round().astype(int)
    return {"sha256": h.hexdigest(), "sample": [float(x) for x in flat[pick]], "n_updates": model.n_updates_done}


def machine() -> dict:
    return {"cpu": th.backends.cpu.get_cpu_capability(), "torch": th.__version__, "numpy": np.__version__}


@pytest.mark.parametrize("name", sorted(_cases()))
def test_training_is_bit_identical_to_the_recorded_commit(name):
    recorded = json.loads(RECORD.read_text())
    assert name in recorded["cases"], f"{name} has no recorded hash: python -m tests.test_bit_identity --record"
    want = recorded["cases"][name]
    got = fingerprint_of(train_case(name))
    assert got["n_updates"] == want["n_updates"] == UPDATES
    if recorded["machine"] == machine():
        assert got["sha256"] == want["sha256"], f"{name}: the weights differ from the recorded commit {recorded['commit']}"
    else:  # another CPU kind rounds differently: the same arithmetic to 1e-4
        np.testing.assert_allclose(got["sample"], want["sample"], rtol=1e-4, atol=1e-6)


def test_every_case_trains_differently():
    # an option that had no effect at this size would hold nothing: each case's weights are its own
    hashes = [c["sha256"] for c in json.loads(RECORD.read_text())["cases"].values()]
    assert len(set(hashes)) == len(hashes)


def test_the_fingerprint_sees_a_one_ulp_change():
    model = train_case("zoo:rtpc")
    before = fingerprint_of(model)
    with th.no_grad():
        p = next(model.policy.parameters())
        p.view(-1)[0] = th.nextafter(p.view(-1)[0], th.tensor(np.inf))
    assert fingerprint_of(model)["sha256"] != before["sha256"]


def _record() -> None:
    import subprocess

    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    cases = {}
    for name in sorted(_cases()):
        cases[name] = fingerprint_of(train_case(name))
        print(name, cases[name]["sha256"][:16], flush=True)
    RECORD.parent.mkdir(exist_ok=True)
    RECORD.write_text(json.dumps({"commit": commit, "machine": machine(), "cases": cases}, indent=1) + "\n")


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: python -m tests.test_bit_identity --record")
    _record()
