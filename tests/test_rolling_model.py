"""The rolling/sliding model (thesis §5.5.1) against a plain fixed-step integration of the
thesis' literal rules. The reference knows nothing of the exact mode's assumption for
v_rel = 0 under a large force (grip: rolling without slip held by friction); its sign
chatter there averages to the same motion, which is what the assumption claims."""

from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np
import pytest

from controller.strategies import PartiallyClosedLoop
from estimator.params import STANDARD_GRAVITY_M_PER_S2, HammerParams
from firmware_sim.plant import ROLLING_BAND_M_PER_S, simulate_exact

P = HammerParams()


@numba.njit(cache=False)
def literal_rules(
    m: float,
    k: float,
    force: float,
    length: float,
    e: float,
    r: float,
    fmu: float,
    band: float,
    t_s: float,
    n_impacts: int,
    dt: float,
) -> np.ndarray:
    """Semi-implicit Euler; partial loop; impacts located by linear interpolation."""
    x, v, om, t = length, 0.0, 0.0, 0.0
    level, t_switch = -1.0, t_s
    out = np.zeros(n_impacts)
    n = 0
    while n < n_impacts and t < 50.0:
        if t >= t_switch:
            level, t_switch = 1.0, math.inf
        f_net = force * level - (k * x if x < 0.0 else 0.0)
        v_rel = v - r * om
        if abs(v_rel) < band and abs(f_net) < fmu:
            acc = f_net / m
            dom = acc / r
        else:
            s = 1.0 if v_rel > 0.0 else -1.0
            acc = (f_net - fmu * s) / m
            dom = 2.5 * fmu * s / (m * r)
        v_new = v + acc * dt
        x_new = x + v_new * dt
        om += dom * dt
        if x_new >= length and v_new > 0.0:
            frac = (length - x) / (x_new - x)
            t_hit = t + frac * dt
            out[n] = t_hit
            n += 1
            x_new = length
            v_new = -e * v_new
            level, t_switch = -1.0, t_hit + t_s
        x, v = x_new, v_new
        t += dt
    return out


@pytest.mark.parametrize("mu_k", [0.2, 0.05])
def test_rolling_model_matches_literal_rules(mu_k: float) -> None:
    p = dataclasses.replace(P, mu_k=mu_k)
    fmu = mu_k * p.mass * STANDARD_GRAVITY_M_PER_S2
    t_s = 0.05
    n = 6
    exact = simulate_exact(
        dataclasses.replace(p, friction_model="rolling"), PartiallyClosedLoop(t_s), n
    ).impact_times
    refs = [
        literal_rules(
            p.mass,
            p.k,
            p.force,
            p.length,
            p.e,
            p.sphere_radius,
            fmu,
            ROLLING_BAND_M_PER_S,
            t_s,
            n,
            dt,
        )
        for dt in (4e-6, 1e-6)
    ]
    err_coarse = np.max(np.abs(refs[0] / exact - 1))
    err_fine = np.max(np.abs(refs[1] / exact - 1))
    # first order in dt: a 4x finer step must bring the reference ~4x closer
    assert err_fine < 3e-5
    assert err_fine < err_coarse / 2.5


def test_rolling_slower_than_frictionless_and_faster_than_full_sliding() -> None:
    t_s = 0.05
    rolling = simulate_exact(
        dataclasses.replace(P, friction_model="rolling"), PartiallyClosedLoop(t_s), 40
    ).impact_speeds
    free = simulate_exact(P, PartiallyClosedLoop(t_s), 40).impact_speeds
    sliding = simulate_exact(
        dataclasses.replace(P, friction=P.rolling_friction), PartiallyClosedLoop(t_s), 40
    ).impact_speeds
    assert np.all(rolling[5:] < free[5:])
    assert np.all(rolling[5:] > sliding[5:])
