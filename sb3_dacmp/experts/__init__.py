"""Experts (prior policies): the interface, the RRT* arm planner, the generalized-Jacobian arm servo, the
attitude PID, their composite, the trajectory-optimisation expert (CasADi, the ``trajopt`` extra)."""

from .base import ExpertPolicy, make_expert
from .composite import CompositeExpert, JointExpert, paper_prior
from .gjm import GeneralizedJacobianArmExpert, gjm_prior, generalized_jacobian
from .pid import AttitudePID, PIDExpert
from .registry import default_expert, env_id_of, register_default_expert
from .rrt import RRTStarArmExpert
from .trajopt import TrajOptExpert, trajopt_prior

__all__ = ["ExpertPolicy", "make_expert", "CompositeExpert", "JointExpert", "paper_prior", "AttitudePID", "PIDExpert", "RRTStarArmExpert",
           "GeneralizedJacobianArmExpert", "gjm_prior", "generalized_jacobian",
           "TrajOptExpert", "trajopt_prior",
           "default_expert", "env_id_of", "register_default_expert"]
