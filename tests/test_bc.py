"""DualPPO's imitation term (``bc_coef``): it sees exactly the steps the expert executed, its
value is the squared distance of the actor's mean to those actions, it pulls the mean toward
them, it ends with guidance, and bad specs are refused by name."""

import numpy as np
import pytest
import torch as th

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO
from sb3_dacmp.experts.composite import CompositeExpert
from sb3_dacmp.experts.pid import PIDExpert
from sb3_dacmp.train import parse_bc_coef

from .test_resume import ScriptedArm

N_ENVS, N_STEPS = 2, 60  # episodes of 50 steps: the first ones end inside the rollout (relabelled)


class RecordingArm(ScriptedArm):
    """The scripted arm, keeping every action it proposed (one row per rollout step)."""

    def __init__(self, n_envs=1):
        super().__init__(n_envs)
        self.proposed = []

    def _act(self, infos):
        out = super()._act(infos)
        self.proposed.append(out["manipulator"].copy())
        return out


class EveryEpisode:
    """A relabeller that replays every episode unchanged, with zero rewards."""

    agent, info_keys = "manipulator", ()

    def relabel(self, obs, infos):
        return obs.astype(np.float32), np.zeros(len(obs) - 1, np.float32)


def _model(bc_coef, arm=None, **kw):
    env = SpaceManipulatorVecEnv(N_ENVS)
    env.seed(5)
    arm = arm or RecordingArm(N_ENVS)
    kw = {"n_epochs": 1, "batch_size": N_STEPS * N_ENVS, "k_g": 4, "her_updates": 4, "train_precision": "fp32", **kw}
    return DualPPO("DualAgentPolicy", env, n_steps=N_STEPS, expert=CompositeExpert(N_ENVS, experts={"manipulator": arm, "base": PIDExpert(N_ENVS)}),
                   policy_kwargs=dict(net_arch=[16, 16]), seed=1, bc_coef=bc_coef, **kw)


def _rows(x):
    """A buffer array as (n_steps, n_envs, ...): training flattens SB3's buffer env-major."""
    return x.reshape(N_ENVS, N_STEPS, -1).swapaxes(0, 1) if len(x) == N_ENVS * N_STEPS else x


def _mean_sq(model, agent="manipulator"):
    """The squared distance of the actor's mean to the stored actions on the expert's steps,
    computed from the buffer with the model's current parameters."""
    buf = model.rollout_buffer[agent]
    mask = model._expert_steps
    obs = th.as_tensor(_rows(buf.observations)[mask])
    with th.no_grad():
        mean = model.policy.policies[agent].get_distribution(obs).distribution.mean.numpy()
    return float(((mean - _rows(buf.actions)[mask]) ** 2).sum(-1).mean())


def test_the_expert_steps_are_those_on_which_the_expert_acted():
    arm = RecordingArm(N_ENVS)
    model = _model(1.0, arm=arm)
    model.learn(N_STEPS * N_ENVS)
    mask = model._expert_steps
    proposed = np.stack(arm.proposed)  # (n_steps, n_envs, 6)
    stored = _rows(model.rollout_buffer["manipulator"].actions)
    assert mask.shape == (N_STEPS, N_ENVS) and proposed.shape == stored.shape
    assert 0.5 < mask.mean() < 0.9  # TESG at update 0 executes the expert with probability 1 - p0 = 0.7
    np.testing.assert_allclose(stored[mask], proposed[mask], rtol=0, atol=1e-6)
    # the agent's own (sampled) actions are nowhere the expert's
    assert np.abs(stored[~mask] - proposed[~mask]).max(axis=-1).min() > 1e-4


def test_the_logged_term_is_the_mean_squared_distance_on_the_expert_steps_only():
    # learning rate 0: the parameters of the one gradient step are the rollout's, so the term
    # can be recomputed from the buffer; relabelled episodes join the minibatch but not the term
    model = _model(2.0, learning_rate=0.0, critic_learning_rate=0.0, relabeller=EveryEpisode())
    model.learn(N_STEPS * N_ENVS)
    assert model._her_data is not None and model._her_data["episodes"] > 0
    assert model.timings["bc_loss_manipulator"] == pytest.approx(_mean_sq(model), rel=1e-5)
    assert model.timings["bc_loss_base"] == pytest.approx(_mean_sq(model, "base"), rel=1e-5)


def test_the_term_pulls_the_actor_mean_toward_the_expert():
    # the same rollout (same seed, the term acts only in the gradient steps), trained with and without
    kw = dict(n_epochs=10, batch_size=30, learning_rate=1e-3)  # 40 gradient steps
    plain = _model(0.0, **kw)
    plain.learn(N_STEPS * N_ENVS)
    imitating = _model({"manipulator": 5.0}, **kw)  # built after the first learned: the global random streams are seeded per model
    imitating.learn(N_STEPS * N_ENVS)
    plain._expert_steps = imitating._expert_steps  # plain records none; the two rollouts are the same
    np.testing.assert_array_equal(plain.rollout_buffer["manipulator"].actions, imitating.rollout_buffer["manipulator"].actions)
    assert _mean_sq(imitating) < 0.7 * _mean_sq(plain)
    assert "bc_loss_base" not in imitating.timings  # only the agent named


def test_the_term_ends_with_guidance():
    model = _model(1.0, k_g=1)  # updates 0 and 1 guided, 2 not
    model.learn(3 * N_STEPS * N_ENVS)
    assert model.n_updates_done == 3
    assert model._expert_steps is None and "bc_loss_manipulator" not in model.timings


def test_bc_coef_is_saved_with_the_model(tmp_path):
    model = _model({"manipulator": 0.25})
    model.save(tmp_path / "m.zip")
    loaded = DualPPO.load(tmp_path / "m.zip", env=model.get_env(), expert=model.expert)
    assert loaded.bc_coef == {"manipulator": 0.25} and loaded._bc == {"manipulator": 0.25}


@pytest.mark.parametrize("bc, kw, match", [
    (-1.0, {}, "bc_coef must be a finite number >= 0"),
    (float("nan"), {}, "bc_coef must be a finite number >= 0"),
    (True, {}, "bc_coef must be a finite number >= 0"),
    ("0.5", {}, "bc_coef must be a finite number >= 0"),
    ({"manipulator": -2}, {}, r"bc_coef\['manipulator'\] must be"),
    ({"nobody": 1.0}, {}, "bc_coef names agents"),
    (1.0, {"guidance": "linear"}, "only TESG switching stores"),
    ({"base": 1.0}, {"guidance_agents": ["manipulator"]}, "for which the expert does not act"),
])
def test_bad_bc_coef_is_refused_by_name(bc, kw, match):
    with pytest.raises(ValueError, match=match):
        _model(bc, **kw)


def test_guidance_none_refuses_a_positive_coefficient():
    env = SpaceManipulatorVecEnv(N_ENVS)
    with pytest.raises(ValueError, match="only TESG switching stores"):
        DualPPO("DualAgentPolicy", env, n_steps=N_STEPS, guidance="none", bc_coef=1.0, policy_kwargs=dict(net_arch=[8]))


def test_cli_parses_bc_coef():
    assert parse_bc_coef("0.5") == 0.5
    assert parse_bc_coef("manipulator=0.5,base=0") == {"manipulator": 0.5, "base": 0.0}
    for bad in ("x", "manipulator=", "=1", "a=1,a=2"):
        with pytest.raises(ValueError, match="--bc-coef takes"):
            parse_bc_coef(bad)


def test_train_cli_passes_bc_coef_and_refuses_it_without_tesg(tmp_path, monkeypatch, capsys):
    import json

    from sb3_dacmp import train

    monkeypatch.chdir(tmp_path)
    common = ["--n-envs", "2", "--n-steps", "50", "--batch-size", "50", "--her-updates", "0", "--eval-episodes", "0",
              "--eval-every", "0", "--iterations", "1"]
    with pytest.raises(SystemExit):
        train.main(["--name", "bad", "--guidance", "none", "--bc-coef", "1", *common])
    assert "--bc-coef imitates the expert's executed actions" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["--name", "bad", "--bc-coef", "manipulator=-1", *common])
    assert "bc_coef['manipulator'] must be a finite number >= 0" in capsys.readouterr().err
    train.main(["--name", "b", "--expert", "gjm", "--bc-coef", "manipulator=0.5", *common])
    model = DualPPO.load(tmp_path / "runs" / "b" / "model.zip", device="cpu")
    assert model.bc_coef == {"manipulator": 0.5}
    assert json.loads((tmp_path / "runs" / "b" / train.RUN_CONFIG).read_text())["bc_coef"] == "manipulator=0.5"
    header, values = (line.split(",") for line in (tmp_path / "runs" / "b" / "b_curve.csv").read_text().splitlines()[:2])
    assert "bc_loss_base" not in header  # the named agent only
    assert float(values[header.index("bc_loss_manipulator")]) > 0  # its value: test_the_logged_term_is_...
