"""The convex local problem of one CAV (paper eqs. 22–27) as a cvxpy problem with Parameters.

This module only builds the problem; :class:`~signalfree.vehicle_agent.mpc.LocalMpc` sets its
Parameters each step and solves it (through cvxpy, or through the Clarabel fast path of
``clarabel_fastpath.py``). ``docs/models.md`` §5 has every equation. Over the horizon
j = 0..N-1 from the measured state at grid step k, in scaled units (E in kJ, forces in kN,
time in s, fuel in g: ``KJ``, ``KN``, ``MS`` convert),

- variables: E_{1..N}, ζ_{0..N-1}, speed lower bounds w_{1..N} ≤ sqrt(2E/m), two scalar slacks
  σ on the time lower bounds, and per type: sHEV F_PS and the running sum S_j = Σ_{i≤j} F_SS,i
  (F_SS = S_j − S_{j−1}); CV F_t; BEV the running battery energy U_j = Σ_{i≤j} Δs (F_m,i + β q_i)
  and the loss epigraph q (F_m = (U_j − U_{j−1})/Δs − β q_j); t and fuel are expressions;
- dynamics: the exact discrete E row, E_{j+1} = a E_j + b (F_w − F_r), solved for the friction
  brake: F_b = (E_{j+1} − a E_j)/b + F_r − F_t is an expression, so the row holds exactly and
  every bound on F_b (F_b ≤ 0, the braking bound) is a row on E and the traction forces. These
  substitutions are equivalent to the variables F_SS, F_m, F_b with their equality rows, and
  make Clarabel's KKT system smaller (sHEV 786 rows instead of 906);
- time: ζ_j ≥ 2/(w_j + w_{j+1}) (trapezoid, default) or ζ_j ≥ 1/w_j (the paper's Euler);
- every time LOWER bound (rear-end eq. 22 with β and t_δ, lateral eq. 23, opposite eq. 25) is
  put on a conservative linear estimate of the TRUE time of the planned speeds: the tangent of
  τ(E_j, E_{j+1}) = 2Δs / (sqrt(2E_j/m) + sqrt(2E_{j+1}/m)) at a reference plan, whose
  coefficients are the Parameters ``tau_c``, ``g_prev``, ``g_next`` (``LocalMpc`` computes
  them, and re-linearises);
- terminal speed: the box ``E_lo`` ≤ E ≤ ``E_hi``, which ``LocalMpc`` narrows to a band around
  E = ½ m v̄² at and past L+S;
- objective eq. 27 (and its CV / BEV analogue) plus ρ·σ.

Every value that changes between steps is a ``cp.Parameter``, so the problem is DPP and is
canonicalised once.

Use::

    form = MpcFormulation("shev", params)
    form.E0.value = 60.0  # [kJ]; ... every Parameter of form.problem
    form.problem.solve(solver=cp.CLARABEL)
    vals = {name: var.value for name, var in form.variables().items()}
    vals = form.complete(vals, e0_kj=60.0)  # adds the slacks "sig" [s] and forces [kN]
"""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np

from signalfree.common.fits import velocity_upper_fit
from signalfree.common.models import (energy_step_coefficients, shev_a_soc_per_j,
                                      shev_charge_rate_per_j)
from signalfree.common.params import Params

KJ = 1e3  # J per kJ
KN = 1e3  # N per kN
MS = 1e3  # ms per s


class MpcFormulation:
    """The cvxpy problem of one vehicle type, with every step-dependent value a Parameter.

    The variables are chosen so that the only equality rows are those cvxpy adds itself (the
    running sum of the time tangents): the braking force F_b is the dynamics solved for it (so
    the E row holds by construction), the sHEV's SS force is the difference of its running sum
    S (whose values the SOC bounds need), and the BEV's motor force is the difference of the
    running battery energy U less its loss. Each removed equality row and variable is one row
    and column less in Clarabel's KKT system, which is what a solve's time scales with.
    """

    def __init__(self, vtype: str, params: Params) -> None:
        self.vtype = vtype
        road, body, st = params.road, params.body, params.solver
        N = road.horizon_steps
        ds = road.ds_m
        self.ds = ds
        m_t = body.mass_kg / 1e3  # mass in tonnes: kN = t·m/s²
        self.c_speed = 2.0 * KJ / body.mass_kg  # v² = c·E[kJ]
        a_e, b_e = energy_step_coefficients(params)
        fr = body.rolling_force_n / KN
        self.a_e, self.b_e, self.fr = a_e, b_e, fr
        fit = velocity_upper_fit(body.mass_kg, road.v_min_mps, road.v_max_mps)
        self.fit = fit
        w = params.weights

        P = cp.Parameter
        self.E0 = P(name="E0", nonneg=True)  # [kJ]
        self.v0 = P(name="v0", nonneg=True)  # [m/s]
        self.zeta0_lb = P(name="zeta0_lb", nonneg=True)  # Euler only: 1/v0
        self.E_lo = P(N, name="E_lo")
        self.E_hi = P(N, name="E_hi")
        self.tau_c = P(N, name="tau_c")  # constant part of the linearised true step time
        self.g_prev = P(N, name="g_prev")  # ∂τ_j/∂E_j  (g_prev[0] multiplies 0)
        self.g_next = P(N, name="g_next")  # ∂τ_j/∂E_{j+1}
        self.t_lb = P(N, name="t_lb")  # combined time lower bounds, relative to t(k)
        self.t_beta = P(N, name="t_beta")  # β lower bound rhs, relative to t(k)
        self.store_lo = P(name="store_lo")  # SOC / battery-energy bounds, relative to now
        self.store_hi = P(name="store_hi")
        # 1/v of each step at the reference plan (true, trapezoid): what the power bounds use
        # with solver.power_bounds = "reference" (the relaxed ζ would let them be gamed)
        self.zeta_ref = P(N, name="zeta_ref", nonneg=True)

        self.E = cp.Variable(N, name="E")
        self.zeta = cp.Variable(N, name="zeta")
        self.wv = cp.Variable(N, name="w")  # w_j ≤ sqrt(2E_j/m)
        # the slacks in ms: their cost ρ·σ then has a coefficient like the others' (ρ = 1e3 per
        # s), which takes Clarabel ~10% fewer iterations (no attribute: cvxpy would substitute)
        self.sig_ms = cp.Variable(2, name="sigma_ms")
        sig = self.sig_ms / MS
        # F1 is F_PS (sHEV) or F_t (CV) as a variable; the BEV's F_m is an expression of U, q
        self.F1 = cp.Variable(N, name="F_primary") if vtype != "bev" else None
        self.S2 = cp.Variable(N, name="F_ss_sum") if vtype == "shev" else None  # Σ_{i≤j} F_SS
        self.U = cp.Variable(N, name="E_batt_sum") if vtype == "bev" else None  # [kJ]
        self.q = cp.Variable(N, name="q_loss") if vtype == "bev" else None

        def diff0(x):  # x_j − x_{j−1} with x_{−1} = 0
            return x - cp.hstack([np.zeros(1), x[:-1]])

        E_prev = cp.hstack([cp.reshape(self.E0, (1,), order="F"), self.E[:-1]])
        # dynamics E_{j+1} = a E_j + b (F_w − F_r), solved for the wheel force
        F_w = (self.E - a_e * E_prev) / b_e + fr
        if vtype == "bev":
            beta_kw = params.bev.loss_coeff_per_w * KJ  # [1/kW]
            F1 = diff0(self.U) / ds - beta_kw * self.q  # battery energy per step = ds (F + β q)
        else:
            F1 = self.F1
        F2 = diff0(self.S2) if vtype == "shev" else None
        F_t = F1 + (F2 if F2 is not None else 0)
        Fb = F_w - F_t  # the friction brake takes the rest of the wheel force
        cons = [
            self.E >= self.E_lo,
            self.E <= self.E_hi,
            # w_j² ≤ c E_j  as  ||(2 w_j, c E_j − 1)|| ≤ c E_j + 1
            cp.SOC(self.c_speed * self.E + 1,
                   cp.vstack([2 * self.wv, self.c_speed * self.E - 1]), axis=0),
            Fb <= 0,
            self.sig_ms >= 0,
        ]
        if st.trapezoid_time:
            w_prev = cp.hstack([cp.reshape(self.v0, (1,), order="F"), self.wv[:-1]])
            # ζ_j (w_j + w_{j+1}) ≥ 2  as  ||(2√2, ζ_j − w_j − w_{j+1})|| ≤ ζ_j + w_j + w_{j+1}
            wsum = w_prev + self.wv
            cons.append(cp.SOC(self.zeta + wsum,
                               cp.vstack([np.full(N, 2 * math.sqrt(2)), self.zeta - wsum]),
                               axis=0))
        else:
            # ζ_0 ≥ 1/v_0 (known); ζ_j w_j ≥ 1 for j ≥ 1
            cons += [self.zeta[0] >= self.zeta0_lb,
                     cp.SOC(self.zeta[1:] + self.wv[:-1],
                            cp.vstack([np.full(N - 1, 2.0), self.zeta[1:] - self.wv[:-1]]),
                            axis=0)]
        # conservative linearised true time, relative to t(k): t_rel[j] = t(k+j+1) − t(k)
        # solver.time_bounds = "relaxed": the bounds on Σζ Δs, as printed (loose: docs/models.md §5.4)
        t_rel = (tangent_time(self.tau_c, self.g_prev, self.g_next, self.E)
                 if st.time_bounds == "tangent" else ds * cp.cumsum(self.zeta))
        k_beta = fit.a1_mps_per_j * KJ / abs(road.a_min_mps2)  # [s per kJ]
        self.k_beta = k_beta
        cons += [t_rel + sig[0] >= self.t_lb,
                 t_rel - k_beta * self.E + sig[1] >= self.t_beta]
        cons.append(F_w <= m_t * road.a_max_mps2)  # traction limit
        # the time per metre the power bounds (P_min/v ≤ F ≤ P_max/v) and the BEV loss use
        zp = self.zeta if st.power_bounds == "relaxed" else self.zeta_ref
        amin_f = m_t * road.a_min_mps2
        if vtype == "shev":
            sh = params.shev
            cons += [F1 >= 0, F1 <= sh.ps_power_max_w / KJ * zp,
                     F2 >= sh.ss_power_min_w / KJ * zp,
                     F2 <= sh.ss_power_max_w / KJ * zp]
            regen = sh.ss_power_min_w / KJ
            a_soc_kj = shev_a_soc_per_j(params) * KJ  # SOC per kJ of SS energy
            soc_rel = a_soc_kj * ds * self.S2
            cons += [soc_rel >= self.store_lo, soc_rel <= self.store_hi]
            fuel = cp.sum(sh.idle_fuel_g_per_s * ds * self.zeta + sh.fuel_g_per_kj * ds * F1)
            soc_end = soc_rel[N - 1]
            # eq. 27's charge-sustaining term; with soc_reference = "trip" the deviation is
            # counted from the trip's initial SOC (soc_offset = SOC(k) − SOC_0), not from SOC(k)
            self.soc_offset = P(name="soc_offset")
            energy_cost = w.fuel_per_g * fuel + w.soc_dev * cp.square(self.soc_offset + soc_end)
            if w.soc_terminal > 0:
                # SOC(end) ≥ SOC_0 as an exact penalty on its one-sided violation: the row of
                # the exit (or the horizon's end) gets SOC_0 − SOC(k) in soc_term_lo, every
                # other row a value it never binds (docs/models.md §8). Two things the W4
                # form's SOC leaves out, each measured to leave trips short of SOC_0:
                # - the kinetic energy above the exit's counts as charge: a horizon that ends
                #   short of the exit could otherwise meet the row by planning to brake to rest
                #   on its last steps and regenerate, which the exit's v̄ never lets happen;
                # - charge is counted at the rate the pack takes at its charging limit (eq. 13,
                #   8 % below the fit's): the approach to the exit regenerates at that limit,
                #   with no SS power left to make up the fit's optimism by engine charging.
                #   Each step's SOC change is then a_SOC e − δ max(0, −e) for its SS energy e
                #   (δ = |a_SOC| − |a_ch|), concave in e, so the row stays convex; the charge
                #   stored per step is a variable between max(0, −e) and the charging limit.
                a_ch_kj = shev_charge_rate_per_j(params) * KJ  # SOC per kJ stored (< 0)
                delta_kj = abs(a_soc_kj) - abs(a_ch_kj)
                self.soc_charge = cp.Variable(N, name="soc_charge")  # [kJ] stored per step
                cons += [self.soc_charge >= 0, self.soc_charge >= -ds * F2,
                         self.soc_charge <= -sh.ss_power_min_w / KJ * ds * zp]
                e_exit_kj = 0.5 * body.mass_kg * road.v_exit_mps ** 2 / KJ
                kinetic_soc = abs(a_ch_kj) * (self.E - e_exit_kj)
                self.soc_term_lo = P(N, name="soc_term_lo")
                self.soc_term_slack = cp.Variable(name="soc_term_slack")
                cons += [soc_rel - delta_kj * cp.cumsum(self.soc_charge) + kinetic_soc
                         + self.soc_term_slack >= self.soc_term_lo,
                         self.soc_term_slack >= 0]
                energy_cost = energy_cost + w.soc_terminal * self.soc_term_slack
        elif vtype == "cv":
            cv = params.cv
            cons += [F1 >= 0, F1 <= cv.power_max_w / KJ * zp]
            regen = 0.0
            fuel = cp.sum(cv.idle_fuel_g_per_s * ds * self.zeta + cv.fuel_g_per_kj * ds * F1)
            energy_cost = w.fuel_per_g * fuel
        else:
            bev = params.bev
            self.beta_kw = beta_kw
            cons += [F1 >= bev.motor_power_min_w / KJ * zp,
                     F1 <= bev.motor_power_max_w / KJ * zp,
                     # q_j ≥ F_j² / ζ_j  (rotated cone: ||(2F, q − ζ)|| ≤ q + ζ)
                     cp.SOC(self.q + zp, cp.vstack([2 * F1, self.q - zp]), axis=0)]
            regen = bev.motor_power_min_w / KJ
            used = self.U  # Σ ds (F_m + β q) ≥ 0 when discharging [kJ]
            cons += [-used >= self.store_lo, -used <= self.store_hi]
            energy_cost = w.elec_per_kj * used[N - 1]
        if st.braking_bound == "tyre":
            cons.append(F_w >= amin_f)
        else:  # eq. 4 as printed: m a_min − F_t,min ≤ F_b with F_t,min = P_min ζ
            cons.append(Fb >= amin_f - regen * zp)
        time_cost = w.time_per_s * ds * cp.sum(self.zeta)
        brake_cost = w.brake_per_kj * ds * cp.sum(-Fb)
        slack_cost = st.slack_penalty_per_s * cp.sum(sig)
        self.problem = cp.Problem(
            cp.Minimize(time_cost + brake_cost + energy_cost + slack_cost), cons)

    def variables(self) -> dict[str, cp.Variable]:
        """The variables a solve reads back, by name."""
        names = {"E": self.E, "zeta": self.zeta, "sig_ms": self.sig_ms, "F1": self.F1,
                 "S2": self.S2, "U": self.U, "q": self.q}
        return {k: v for k, v in names.items() if v is not None}

    def complete(self, vals: dict[str, np.ndarray], e0_kj: float) -> dict[str, np.ndarray]:
        """Add what the solved variables define, by the problem's own expressions: the slacks
        ``sig`` [s] and the forces ``F1``, ``F2``, ``Fb`` [kN]."""
        vals["sig"] = vals["sig_ms"] / MS
        E = vals["E"]
        E_prev = np.concatenate([[e0_kj], E[:-1]])
        F_w = (E - self.a_e * E_prev) / self.b_e + self.fr
        if self.vtype == "bev":
            F1 = _diff0(vals["U"]) / self.ds - self.beta_kw * vals["q"]
        else:
            F1 = vals["F1"]
        F2 = _diff0(vals["S2"]) if self.vtype == "shev" else np.zeros_like(E)
        vals["F1"], vals["F2"], vals["Fb"] = F1, F2, F_w - F1 - F2
        return vals


def tangent_time(tau_c, g_prev, g_next, E: cp.Expression) -> cp.Expression:
    """The linearised true time of a plan, relative to its start: element j is t(k+j+1) − t(k).

    Each step's true time τ(E_j, E_{j+1}) is replaced by its tangent at a reference,
    ``tau_c + g_prev·E_j + g_next·E_{j+1}`` (coefficients from
    :func:`~signalfree.vehicle_agent.mpc.time_tangents`; E_0, the measured energy, is data, so
    ``g_prev[0]`` multiplies 0). τ is convex, so the tangent never exceeds it: a lower bound
    on this expression is a conservative lower bound on the true time. ``E`` [kJ] is
    E_{1..N}; the coefficients may be Parameters or arrays.
    """
    E_prev0 = cp.hstack([np.zeros(1), E[:-1]])
    return cp.cumsum(tau_c + cp.multiply(g_prev, E_prev0) + cp.multiply(g_next, E))


def _diff0(x: np.ndarray) -> np.ndarray:
    """x_j − x_{j−1} with x_{−1} = 0."""
    d = x.copy()
    d[1:] -= x[:-1]
    return d
