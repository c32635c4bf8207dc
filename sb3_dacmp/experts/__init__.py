"""Experts (prior policies): the interface, the RRT* arm planner, the generalized-Jacobian arm servo, the
attitude PID, their composite, the trajectory-optimisation expert (CasADi, the ``trajopt`` extra).

The names are imported when first used (PEP 562), so that the algorithm can import the interface
(:mod:`.base`) and the registry (:mod:`.registry`) without importing the spacecraft experts and,
through them, the environment.
"""

import importlib

_WHERE = {
    "ExpertPolicy": "base", "make_expert": "base",
    "CompositeExpert": "composite", "JointExpert": "composite", "paper_prior": "composite",
    "GeneralizedJacobianArmExpert": "gjm", "gjm_prior": "gjm", "generalized_jacobian": "gjm",
    "AttitudePID": "pid", "PIDExpert": "pid",
    "default_expert": "registry", "env_id_of": "registry", "register_default_expert": "registry",
    "default_action_filter": "registry", "register_default_action_filter": "registry",
    "RRTStarArmExpert": "rrt",
    "ForecastDescentArmExpert": "descent", "descent_prior": "descent",
    "TrajOptExpert": "trajopt", "trajopt_prior": "trajopt",
}
__all__ = list(_WHERE)


def __getattr__(name):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_WHERE))
