"""Sampled measurements of a fleet and the Fisher information of discrete samples.

`Measurements` holds P samples z_p = y(x_p, t_p) + noise_p (eq. 4 sampled at
discrete times): their times, the index of the sensor that took each, its
position, the value and the noise's standard deviation. The simulator returns
them, the estimator fits them, and they concatenate along an experiment.

`sample_information` is the FIM of such samples,

    M_samples = sum_p g(x_p, t_p) g(x_p, t_p)^T / sigma_p^2,

exactly (no quadrature: one term per sample; g from the `Solution`, i.e. with
its discretization error). It relates to the continuous FIM of eq. 8
(`oed.core.fim.fisher_information`, which scales each sensor by 1/sigma^2) through
the sampling interval dt: samples every dt of noise variance sigma^2 carry the
information of white noise of intensity sigma^2 dt (eq. 5), and

    dt * M_samples = M_eq8 + (dt / 2) * rate(t_end) - (dt / 2) * rate(t_start) + O(dt^2),

the right Riemann sum of eq. 8's integrand `oed.core.fim.information_rate` on the
sampling clock (samples at t_start + dt, ..., t_end). So dt * M_samples / M_eq8
tends to 1 at first order in dt, and at second order once the end terms are
added (tests/test_online_simulator.py measures both). A planner that adds the
information of past samples to eq. 8's FIM of the remaining window must use one
unit: dt * M_samples in eq. 8's, or M_samples with the window's FIM divided by dt.
"""

from __future__ import annotations

# The types live in the core, which the loop and the plugins share; this module keeps their story.
from oed.closedloop.measurements import Measurements, sample_information

__all__ = ["Measurements", "sample_information"]
