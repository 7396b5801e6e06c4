"""A seeded model of an autopilot's position-estimate error, fitted to what PX4 SIH's EKF2 showed.

Per axis (north and east share the horizontal parameters, down has its own), in metres::

    error(t) = offset + bias(t) + noise(t)

- ``offset``: drawn once per flight, N(0, offset_std): the estimator's local origin is not the true start
  (PX4: the EKF's start, 0.02-0.25 m horizontally and -0.52..+0.66 m vertically off, 6 runs);
- ``bias``: a first-order Gauss-Markov process (an Ornstein-Uhlenbeck random walk that returns to zero) with
  stationary standard deviation ``bias_std`` and correlation time ``bias_tau`` (the error's 1/e
  autocorrelation time: 1.3-3.2 s measured), advanced exactly for any step ``dt``;
- ``noise``: white, N(0, noise_std) per step.

:data:`PX4_SIH_FIT` holds the values fitted by :func:`fit_error_series` to
``tools/results/px4_sitl/estimate_vs_truth_run{1,2}.npz`` (LOCAL_POSITION_NED minus SIH truth while in the
air, less the pre-flight origin offset); the offsets' spread is from the six measured runs
(docs/px4-vs-mock.md). Velocity and attitude errors are not modelled (not measured).

The model knows nothing about MAVLink: :class:`sim.autopilot.MockAutopilot` adds :meth:`EstimatorError.error_ned_m`
to the positions it reports, and keeps the true state for the record and the truth feed.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from flightstack.params import check_value, param

__all__ = ["MODELS", "PX4_SIH_FIT", "EstimatorError", "EstimatorErrorParams", "fit_error_series", "gauss_markov_fit"]

MODELS = ("none", "px4")


@dataclass(frozen=True)
class EstimatorErrorParams:
    """Parameters of the estimate-error model (horizontal: per axis, north and east)."""

    offset_h_std_m: float = param(0.13, lo=0.0, hi=10.0, unit="m",
                                  doc="per-flight local-origin offset, north / east, standard deviation")
    offset_v_std_m: float = param(0.52, lo=0.0, hi=10.0, unit="m",
                                  doc="per-flight local-origin offset, down, standard deviation")
    bias_h_std_m: float = param(0.11, lo=0.0, hi=10.0, unit="m",
                                doc="Gauss-Markov bias, north / east: stationary standard deviation")
    bias_v_std_m: float = param(0.16, lo=0.0, hi=10.0, unit="m",
                                doc="Gauss-Markov bias, down: stationary standard deviation")
    bias_tau_h_s: float = param(1.7, lo=0.01, hi=1000.0, unit="s",
                                doc="Gauss-Markov bias, north / east: correlation time (1/e)")
    bias_tau_v_s: float = param(2.0, lo=0.01, hi=1000.0, unit="s", doc="Gauss-Markov bias, down: correlation time")
    noise_h_std_m: float = param(0.003, lo=0.0, hi=10.0, unit="m", doc="white noise per step, north / east")
    noise_v_std_m: float = param(0.003, lo=0.0, hi=10.0, unit="m", doc="white noise per step, down")

    def __post_init__(self) -> None:
        for f in fields(self):
            check_value(f"estimator_error.{f.name}", getattr(self, f.name), float, dict(f.metadata))

    def per_axis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(offset_std, bias_std, bias_tau, noise_std), each an array over N, E, D."""
        return (np.array([self.offset_h_std_m, self.offset_h_std_m, self.offset_v_std_m]),
                np.array([self.bias_h_std_m, self.bias_h_std_m, self.bias_v_std_m]),
                np.array([self.bias_tau_h_s, self.bias_tau_h_s, self.bias_tau_v_s]),
                np.array([self.noise_h_std_m, self.noise_h_std_m, self.noise_v_std_m]))


# Fitted by fit_error_series() to tools/results/px4_sitl/estimate_vs_truth_run{1,2}.npz (08:50 UTC runs): in the
# air, less the pre-flight offset and each series' mean: bias_std / tau horizontal 0.11 m / 1.7 s (4 series:
# 0.08-0.13 m, 0.9-1.9 s), vertical 0.16 m / 2.0 s (0.13-0.18 m, 1.4-2.7 s); the white part is under the
# fit's resolution (sample-to-sample increments 3 mm / sqrt 2 at 27 Hz): 3 mm. The offset carries the
# pre-flight origin offset (sd ~0.1 m / ~0.4 m over six runs) and the in-flight mean a ~16 s flight cannot
# tell from it (RMS 0.10 m / 0.35 m): sqrt of the sum of squares, 0.13 m / 0.52 m.
PX4_SIH_FIT = EstimatorErrorParams()


class EstimatorError:
    """The error process, seeded; :meth:`step` advances it by ``dt_s``, :meth:`error_ned_m` is its value."""

    def __init__(self, params: EstimatorErrorParams = PX4_SIH_FIT, seed: int = 0) -> None:
        self.params = params
        self._rng = np.random.default_rng(seed)
        off_std, self._bias_std, self._tau, self._noise_std = params.per_axis()
        self.offset_ned_m = self._rng.standard_normal(3) * off_std
        self.bias_ned_m = self._rng.standard_normal(3) * self._bias_std  # start in the stationary distribution
        self.noise_ned_m = self._rng.standard_normal(3) * self._noise_std
        self._dt_cached = -1.0
        self._a = np.zeros(3)
        self._b = np.zeros(3)

    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s`` (exact discretisation of the Gauss-Markov process; fresh white noise)."""
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"EstimatorError.step: dt_s {dt_s!r}, expected a finite number > 0")
        if dt_s != self._dt_cached:
            self._a = np.exp(-dt_s / self._tau)
            self._b = self._bias_std * np.sqrt(1.0 - self._a ** 2)
            self._dt_cached = dt_s
        w = self._rng.standard_normal(6)
        self.bias_ned_m = self._a * self.bias_ned_m + self._b * w[:3]
        self.noise_ned_m = self._noise_std * w[3:]

    def error_ned_m(self) -> np.ndarray:
        """The current error (estimate - truth), NED metres."""
        return self.offset_ned_m + self.bias_ned_m + self.noise_ned_m

    def slow_error_ned_m(self) -> np.ndarray:
        """Offset + bias (no white noise): where a controller flying to the estimate puts the vehicle off."""
        return self.offset_ned_m + self.bias_ned_m

    def to_dict(self) -> dict[str, object]:
        return {"params": asdict(self.params), "offset_ned_m": [float(v) for v in self.offset_ned_m]}


def gauss_markov_fit(t_s: np.ndarray, e_m: np.ndarray, max_lag_s: float = 8.0,
                     bin_s: float = 0.1) -> tuple[float, float, float]:
    """(bias_std, tau_s, noise_std) of one error series sampled at irregular times ``t_s``.

    The autocovariance of ``e`` (mean not removed) is estimated in lag bins of ``bin_s``; the Gauss-Markov model
    C(lag) = bias_std^2 exp(-lag / tau) is fitted by least squares on log C over the lags where C > 0 up to its
    first drop under 1/e^2 of C(bin); noise_std^2 = max(0, C(0) - bias_std^2)."""
    t = np.asarray(t_s, float)
    e = np.asarray(e_m, float)
    nbins = int(max_lag_s / bin_s + 0.5) + 1
    n = np.zeros(nbins)
    c = np.zeros(nbins)
    for k in range(1, t.size):  # pairs k samples apart, until every pair is beyond max_lag_s
        lag = t[k:] - t[:-k]
        sel = lag <= max_lag_s
        if not sel.any():
            break
        idx = np.floor(lag[sel] / bin_s + 0.5).astype(int)
        n += np.bincount(idx, minlength=nbins)[:nbins]
        c += np.bincount(idx, (e[k:] * e[:-k])[sel], minlength=nbins)[:nbins]
    c = c / np.maximum(n, 1)
    c0 = float(np.mean(e ** 2))
    k_end = 1
    while k_end < c.size and c[k_end] > c[1] * math.exp(-2.0) and n[k_end] > 0:
        k_end += 1
    k = np.arange(1, max(k_end, 3))
    k = k[(k < c.size) & (c[k] > 0)]
    if k.size < 2:
        return math.sqrt(c0), bin_s, 0.0
    slope, intercept = np.polyfit(k * bin_s, np.log(c[k]), 1)
    tau = -1.0 / slope if slope < 0 else max_lag_s
    var_b = min(math.exp(intercept), c0)
    return math.sqrt(var_b), float(tau), math.sqrt(max(0.0, c0 - var_b))


def fit_error_series(paths: list[str], *, remove_mean: bool = True) -> dict[str, dict[str, float]]:
    """Fit the model to measured series (``estimate_vs_truth_run*.npz``: t_s, est_ned_m, truth_ned_m, in_air,
    preflight_offset_ned_m): per run and axis group (``h``: north and east pooled, ``v``: down) the
    Gauss-Markov fit of the in-air error less the pre-flight offset (``remove_mean``: less each series' own mean
    too, which a ~16 s window cannot tell from the offset; the means' RMS is returned as ``mean_rms_m``); returns
    the RMS / median over runs and the spread."""
    per: dict[str, list[tuple[float, float, float]]] = {"h": [], "v": []}
    means: dict[str, list[float]] = {"h": [], "v": []}
    for p in paths:
        with np.load(p) as z:
            air = z["in_air"].astype(bool)
            t = z["t_s"][air]
            err = (z["est_ned_m"] - z["truth_ned_m"])[air] - z["preflight_offset_ned_m"]
        for axis in range(3):
            e = err[:, axis]
            means["h" if axis < 2 else "v"].append(float(e.mean()))
            per["h" if axis < 2 else "v"].append(gauss_markov_fit(t, e - e.mean() if remove_mean else e))
    out: dict[str, dict[str, float]] = {}
    for g, rows in per.items():
        a = np.asarray(rows)
        out[g] = {"bias_std_m": float(np.sqrt(np.mean(a[:, 0] ** 2))), "tau_s": float(np.median(a[:, 1])),
                  "noise_std_m": float(np.sqrt(np.mean(a[:, 2] ** 2))), "n_series": len(rows),
                  "mean_rms_m": float(np.sqrt(np.mean(np.square(means[g])))),
                  "bias_std_range_m": [float(a[:, 0].min()), float(a[:, 0].max())],
                  "tau_range_s": [float(a[:, 1].min()), float(a[:, 1].max())]}
    return out
