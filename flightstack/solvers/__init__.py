"""Solvers: batched Lemke LCP (``lcp``), dual-update QPs -> LCPs (``dual_lcp``), piqp/clarabel references
(``qp_reference``), random dual-QP instances (``dual_instances``); the state/input QP lives in ``state_qp``."""

from flightstack.solvers.lcp import LCPStatus, LemkeResult, lemke

__all__ = ["LCPStatus", "LemkeResult", "lemke"]
