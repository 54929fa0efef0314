"""Convex space-domain vehicle models: sHEV (paper eq. 19), CV and BEV, and their discretisation.

The continuous models are linear in the states over distance s, ``dx/ds = A x + B u + B_c``:

- sHEV: x = [t, E, SOC, m_f], u = [F_PS, F_SS, F_b, ζ] (eq. 19, with A, B, B_c as printed).
- CV:   x = [t, E, m_f],      u = [F_t, F_b, ζ], dm_f/ds = α0 ζ + α1 F_t (Willans line).
- BEV:  x = [t, E],           u = [F_m, F_b, ζ]; its battery energy dE_b/ds = F_m + β F_m²/ζ is
  convex but not linear, so it is not part of (A, B) (see ``bev_battery_rate``).

Eq. 20 as printed reuses the continuous matrices. Here the discretisation is exact for inputs
held constant over a step Δs (zero-order hold in space): ``A_d = expm(A Δs)`` and
``B_d = ∫_0^Δs expm(A σ) dσ · B``. Only E has dynamics of its own (the drag term
-2 f_d E / m), so A_d = diag(1, e^{-cΔs}, 1, 1) with c = 2 f_d / m and the E row of B_d is
(1 - e^{-cΔs})/c; every other row is Δs·B. With cΔs = 1.6e-3 the difference from Euler is small
but it makes the plant and the model agree exactly on E at the grid points.

Everything here is in SI units; the MPC rescales (kJ, kN) at its own boundary.

Use::

    model = discrete_model("shev", params)
    x_next = model.A @ x + model.B @ u + model.c
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from signalfree.common.fits import soc_rate, soc_rate_fit
from signalfree.common.params import Params


@dataclass(frozen=True)
class LinearModel:
    """``dx/ds = A x + B u + c`` (continuous) or ``x⁺ = A x + B u + c`` (discrete)."""

    vtype: str
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    ds_m: float | None  # None for the continuous model


def shev_a_soc_per_j(params: Params) -> float:
    """a_SOC* of eq. 15 [1/J], derived from the pack by the constrained least-squares fit."""
    sh = params.shev
    return soc_rate_fit(sh.battery_voc_v, sh.battery_resistance_ohm, sh.battery_capacity_as,
                        sh.ss_power_min_w, sh.ss_power_max_w).a_soc_per_j


def shev_charge_rate_per_j(params: Params) -> float:
    """SOC the pack gains per J stored at its charging limit P_SS,min, by eq. 13 [1/J, < 0
    like a_SOC]: 8 % below |a_SOC| for the default pack, the fit's charging bias (the
    charge-sustaining term counts charge at this rate, docs/models.md §8)."""
    sh = params.shev
    p = sh.ss_power_min_w
    return float(soc_rate(sh.battery_voc_v, sh.battery_resistance_ohm, sh.battery_capacity_as,
                          p)) / p


def continuous_model(vtype: str, params: Params) -> LinearModel:
    """The continuous space-domain model of eq. 19 (sHEV) or its CV / BEV counterpart."""
    body = params.body
    drag = 2.0 * body.drag_kg_per_m / body.mass_kg  # [1/m]
    fr = body.rolling_force_n
    if vtype == "shev":
        sh = params.shev
        a_soc = shev_a_soc_per_j(params)
        A = np.zeros((4, 4))
        A[1, 1] = -drag
        B = np.array([
            [0.0, 0.0, 0.0, 1.0],
            [1.0, 1.0, 1.0, 0.0],
            [0.0, a_soc, 0.0, 0.0],
            [sh.fuel_g_per_kj / 1e3, 0.0, 0.0, sh.idle_fuel_g_per_s],
        ])
        c = np.array([0.0, -fr, 0.0, 0.0])
        return LinearModel("shev", ("t", "E", "SOC", "m_f"), ("F_PS", "F_SS", "F_b", "zeta"),
                           A, B, c, None)
    if vtype == "cv":
        cv = params.cv
        A = np.zeros((3, 3))
        A[1, 1] = -drag
        B = np.array([
            [0.0, 0.0, 1.0],
            [1.0, 1.0, 0.0],
            [cv.fuel_g_per_kj / 1e3, 0.0, cv.idle_fuel_g_per_s],
        ])
        c = np.array([0.0, -fr, 0.0])
        return LinearModel("cv", ("t", "E", "m_f"), ("F_t", "F_b", "zeta"), A, B, c, None)
    if vtype == "bev":
        A = np.zeros((2, 2))
        A[1, 1] = -drag
        B = np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 0.0]])
        c = np.array([0.0, -fr])
        return LinearModel("bev", ("t", "E"), ("F_m", "F_b", "zeta"), A, B, c, None)
    raise ValueError(f"unknown vehicle type {vtype!r}")


def discretise(model: LinearModel, ds_m: float) -> LinearModel:
    """Exact zero-order-hold discretisation over Δs (augmented matrix exponential)."""
    n, m = model.B.shape
    aug = np.zeros((n + m + 1, n + m + 1))
    aug[:n, :n] = model.A
    aug[:n, n:n + m] = model.B
    aug[:n, n + m] = model.c
    phi = expm(aug * ds_m)
    return LinearModel(model.vtype, model.states, model.inputs, phi[:n, :n], phi[:n, n:n + m],
                       phi[:n, n + m], ds_m)


def discrete_model(vtype: str, params: Params) -> LinearModel:
    return discretise(continuous_model(vtype, params), params.road.ds_m)


def energy_step_coefficients(params: Params) -> tuple[float, float]:
    """(a, b) with E_{k+1} = a E_k + b (F_w - F_r): the exact E row of the discrete model."""
    drag = 2.0 * params.body.drag_kg_per_m / params.body.mass_kg
    ds = params.road.ds_m
    a = float(np.exp(-drag * ds))
    return a, float((1.0 - a) / drag)


def bev_battery_rate(force_n: float, zeta_s_per_m: float, params: Params) -> float:
    """dE_b/ds [J/m] = F_m + β F_m² / ζ (P_b = P_m + β P_m² in the space domain)."""
    return force_n + params.bev.loss_coeff_per_w * force_n**2 / zeta_s_per_m


def kinetic_energy_j(v_mps, mass_kg: float):
    return 0.5 * mass_kg * np.asarray(v_mps) ** 2


def speed_mps(energy_j, mass_kg: float):
    return np.sqrt(2.0 * np.maximum(np.asarray(energy_j, dtype=float), 0.0) / mass_kg)
