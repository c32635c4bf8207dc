"""The reference evaluated with other bus-PID gains in its prior (a probe; see README.md here):
``PYTHONPATH=benchmarks/results/bus_mass:. python benchmarks/results/bus_mass/busprobe.py OUT.json MASS_VARIATION JSON_KWARGS``."""
import sys, json
from sb3_dacmp.experts.composite import CompositeExpert
from sb3_dacmp.experts.pid import PIDExpert
from sb3_dacmp.experts.descent import ForecastDescentArmExpert


def prior(n_envs=1, kp=15.0, ki=2.5, kd=800.0, **descent):
    return CompositeExpert(n_envs, experts={"manipulator": ForecastDescentArmExpert(n_envs, **descent),
                                            "base": PIDExpert(n_envs, kp=kp, ki=ki, kd=kd)})


if __name__ == "__main__":
    from sb3_dacmp.evaluation import evaluate_model
    from sb3_dacmp.evaluate import load_model
    out, mass = sys.argv[1], float(sys.argv[2])
    kw = json.loads(sys.argv[3])
    model = load_model("reference")
    cfg = model.residual_config
    print(cfg)
    model.residual_config = {"class": "busprobe.prior", "kwargs": {**cfg.get("kwargs", {}), **kw}}
    res = evaluate_model(model, 200, 1, 2, {"episode_steps": 50, "backend": "pybullet", "goal_choice": "attitude:0.06", "base_mass_variation": mass}, deterministic=True, progress=False)
    print(out, kw, res["ASR"], res["ABAE"])
    json.dump(res, open(out, "w"), default=float)
