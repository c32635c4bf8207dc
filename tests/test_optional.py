"""The package without its optional extras: the algorithm, the env and evaluation import and run;
a command that needs an extra says which one."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCKED = ("ray", "optuna", "pandas", "matplotlib", "mpl_toolkits", "rl_zoo3", "casadi")


@pytest.fixture(scope="module")
def bare_site(tmp_path_factory):
    """This environment's site-packages without the optional extras' packages (links to every other
    entry), for ``python -S``: the packages are absent as on a machine that never installed them."""
    import sysconfig

    site = Path(sysconfig.get_paths()["purelib"])
    bare = tmp_path_factory.mktemp("site")
    for entry in site.iterdir():
        top = entry.name.split("-")[0].split(".")[0].lower()
        if top in BLOCKED or entry.suffix == ".pth":
            continue
        (bare / entry.name).symlink_to(entry)
    return bare


def _run(code: str, site: Path) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": f"{site}{os.pathsep}{ROOT}", "PATH": os.environ.get("PATH", ""), "HOME": os.environ.get("HOME", "/tmp")}
    return subprocess.run([sys.executable, "-S", "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)


def test_core_trains_and_evaluates_without_the_extras(bare_site):
    proc = _run("""
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO
from sb3_dacmp.evaluate import evaluate_model
model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2, episode_steps=10), n_steps=20, batch_size=20, n_epochs=1,
                guidance="none", seed=0, policy_kwargs={"net_arch": [8]})
model.learn(40)
res = evaluate_model(model, episodes=2, env_kwargs={"backend": "momentum", "episode_steps": 10})
import sys
assert not any(m.split(".")[0] in ("ray", "matplotlib", "rl_zoo3", "pandas", "optuna", "casadi") for m in sys.modules)
import importlib.util
assert importlib.util.find_spec("ray") is None and importlib.util.find_spec("rl_zoo3") is None  # really absent
print("ok", res["episodes"])
""", bare_site)
    assert proc.returncode == 0 and "ok 2" in proc.stdout, proc.stderr[-3000:]


@pytest.mark.parametrize("code, extra", [
    ("from sb3_dacmp.experiments.runner import ray_session\nwith ray_session(num_cpus=1): pass", "experiments"),
    ("from sb3_dacmp.zoo import register\nregister()", "zoo"),
    ("from sb3_dacmp.experts import TrajOptExpert\nTrajOptExpert(1)", "trajopt"),
])
def test_a_command_that_needs_an_extra_names_it(code, extra, bare_site):
    proc = _run(code, bare_site)
    assert proc.returncode != 0 and f"pip install 'sb3_dacmp[{extra}]'" in proc.stderr, proc.stderr[-3000:]


def test_require_refuses_a_module_outside_its_extra():
    from sb3_dacmp.optional import require

    with pytest.raises(ValueError, match="not a dependency of the extra"):
        require("numpy", "zoo")
