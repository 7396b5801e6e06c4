"""Prediction models: the quadrotor of the MPC (torch, batched), plus a casadi twin for the NLP baselines."""

from flightstack.models.quadrotor import GRAVITY_MPS2, INPUT_DIM, STATE_DIM, QuadrotorLimits, QuadrotorModel

__all__ = ["GRAVITY_MPS2", "INPUT_DIM", "STATE_DIM", "QuadrotorLimits", "QuadrotorModel"]
