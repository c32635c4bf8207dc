"""Experts (prior policies): the interface, the RRT* arm planner, the attitude PID, their composite."""

from .base import ExpertPolicy, make_expert
from .composite import CompositeExpert, paper_prior
from .pid import AttitudePID, PIDExpert
from .registry import default_expert, env_id_of, register_default_expert
from .rrt import RRTStarArmExpert

__all__ = ["ExpertPolicy", "make_expert", "CompositeExpert", "paper_prior", "AttitudePID", "PIDExpert", "RRTStarArmExpert",
           "default_expert", "env_id_of", "register_default_expert"]
