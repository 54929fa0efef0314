"""The local MPC of one CAV (paper eqs. 22–27), built once with cvxpy Parameters and re-solved.

Formulation (``docs/models.md`` has every equation): over the horizon j = 0..N-1 from the
measured state at grid step k, in scaled units (E in kJ, forces in kN, time in s, fuel in g),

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
  τ(E_j, E_{j+1}) = 2Δs / (sqrt(2E_j/m) + sqrt(2E_{j+1}/m)) at a reference plan (the previous
  plan shifted one step). τ is convex, so true time ≥ tangent ≥ bound: inflating ζ no longer
  helps any constraint, and the plan's promised times are times the vehicle keeps. When the
  bounds need more delay than one tangent allows, the solve is repeated at its own solution
  (convex–concave procedure) before a slack is accepted;
- terminal speed: E = ½ m v̄² at L+S once it is inside the horizon, and held there: positions
  past L+S are a virtual continuation of the road at v̄, costed like any other step (holding
  v̄ costs a constant), so the problem's structure never changes at the end of the road;
- objective eq. 27 (and its CV / BEV analogue) plus ρ·σ.

Every value that changes between steps is a ``cp.Parameter`` (the problem is DPP). The fast path
(``ClarabelPath``) canonicalises once; a solve writes the parameter values straight into the
parameter vector, maps it by one sparse product to the entries of Clarabel's data that depend on
a parameter, and hands those to ``DefaultSolver.update`` as a partial update. The plain path
calls ``problem.solve`` with the same settings.

Use::

    mpc = LocalMpc("shev", params)
    result = mpc.solve(state, TimeBounds.none(params.road.horizon_steps))
    result.status, result.first_input, result.pred_t_s, result.pred_energy_j
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy.lin_ops.lin_op import CONSTANT_ID

from signalfree.common.fits import velocity_upper_fit
from signalfree.common.messages import (
    STATUS_FALLBACK_BRAKE,
    STATUS_FALLBACK_TAIL,
    STATUS_INACCURATE,
    STATUS_OPTIMAL,
    STATUS_SLACK,
)
from signalfree.common.models import energy_step_coefficients, shev_a_soc_per_j
from signalfree.common.params import Params
from signalfree.common.plant import StepInput, VehicleState
from signalfree.common.vocabulary import VEHICLE_TYPES

KJ = 1e3  # J per kJ
KN = 1e3  # N per kN
MS = 1e3  # ms per s
INACTIVE_S = -1.0e3  # right-hand side of a time lower bound that does not apply [s]
EXIT_BAND_KJ = 1e-4  # half-width of the terminal-speed band on E [kJ] (0.1 J)

# Clarabel settings (the tolerances come from ``SolverSettings``). Iterative refinement of the
# KKT solves costs about as much as the rest of a solve here; without it, a smaller static
# regularisation keeps each Newton step as accurate (plans as close to a 1e-10 solve as with
# Clarabel's defaults). A solve that does not end ``Solved`` so is repeated with the defaults.
LEAN_OPTS = {"presolve_enable": False,  # keeps Clarabel's data update available
             "iterative_refinement_enable": False, "static_regularization_constant": 1e-9}
ROBUST_OPTS = {"iterative_refinement_enable": True, "static_regularization_constant": 1e-8}


@dataclass(frozen=True)
class TimeBounds:
    """Predecessor data for one solve (SI). Arrays cover positions k+1..k+N; NaN = no bound."""

    rear_t_s: np.ndarray  # t_h at each position (leader's applied / planned / extrapolated)
    rear_v_mps: np.ndarray  # v_h at each position (known data in β)
    lateral_exit_t_s: float | None = None  # t̂_q(L+S)
    opposite_entry_t_s: float | None = None  # t̂_p(L)
    opposite_exit_t_s: float | None = None  # t̂_p(L+S)

    @classmethod
    def none(cls, horizon: int) -> "TimeBounds":
        nan = np.full(horizon, np.nan)
        return cls(nan, nan.copy())


@dataclass(frozen=True)
class MpcResult:
    status: str
    first_input: StepInput  # [N]
    pred_t_s: np.ndarray  # N+1 true times of the planned speeds, from position k
    pred_energy_j: np.ndarray  # N+1 planned kinetic energies, from position k
    zeta_s_per_m: np.ndarray  # N relaxed time variables
    solve_ms: float  # wall time of the whole step's optimisation
    clarabel_ms: float  # of which inside Clarabel's solve()
    iterations: int  # Clarabel iterations, summed over the solves of this step
    solves: int  # 1 + re-linearisations
    relax_gap: float  # max ζ_j·(v_j+v_{j+1})/2 − 1 over the in-road steps of this plan
    slack_s: float  # largest time-bound violation left in the plan [s]
    inputs: np.ndarray = field(repr=False, default=None)  # (N, 3) planned forces [N]


class _Formulation:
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
        self.p = params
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
        E_prev0 = cp.hstack([np.zeros(1), self.E[:-1]])
        tau_lin = self.tau_c + cp.multiply(self.g_prev, E_prev0) + cp.multiply(self.g_next, self.E)
        t_rel = cp.cumsum(tau_lin)
        k_beta = fit.a1_mps_per_j * KJ / abs(road.a_min_mps2)  # [s per kJ]
        self.k_beta = k_beta
        cons += [t_rel + sig[0] >= self.t_lb,
                 t_rel - k_beta * self.E + sig[1] >= self.t_beta]
        if road.a_max_mps2 is not None:
            cons.append(F_w <= m_t * road.a_max_mps2)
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
        self.forces = [F1, F2, Fb]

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


def _diff0(x: np.ndarray) -> np.ndarray:
    """x_j − x_{j−1} with x_{−1} = 0."""
    d = x.copy()
    d[1:] -= x[:-1]
    return d


class ClarabelPath:
    """Canonicalise once; per solve, map the parameter vector straight to Clarabel's data.

    cvxpy's compiled ``ParamConeProg`` (so there is one formulation) holds, for every nonzero
    of (P, q, A, b), a row of a sparse tensor mapping the parameter vector to its value. Those
    rows are stacked once into one CSR matrix (A negated: cvxpy's ``A x + b ∈ K`` is Clarabel's
    ``A x + s = b``), so the data of a solve is one sparse product whose slices are the nonzero
    VALUES in the sparsity pattern fixed at build time (explicit zeros kept) — which is what
    ``DefaultSolver.update`` takes. The caller writes parameter values into ``pvec`` with
    ``put``; no ``cp.Parameter.value`` is set, and no symbolic work is redone after the first
    solve. A solve that the lean settings do not finish as ``Solved`` is repeated with the
    robust ones (iterative refinement on) on the same data.
    """

    def __init__(self, problem: cp.Problem, settings: clarabel.DefaultSettings,
                 robust_settings: clarabel.DefaultSettings | None = None) -> None:
        data, _chain, _inv = problem.get_problem_data(cp.CLARABEL, enforce_dpp=True)
        prog = data["param_prob"]
        self.prog = prog
        self.settings = settings
        self.robust_settings = robust_settings
        self.cones = _cones(data["dims"])
        self.var_cols = prog.var_id_to_col
        self.solver: clarabel.DefaultSolver | None = None
        self.retries = 0  # solves repeated with the robust settings
        n = prog.x.size
        const_col = prog.param_id_to_col[CONSTANT_ID]
        self.pvec = np.zeros(prog.total_param_size + 1)
        self.pvec[const_col] = 1.0
        self._slices = {pid: slice(col, col + prog.param_id_to_size[pid])
                        for pid, col in prog.param_id_to_col.items() if pid != CONSTANT_ID}

        # A | b: the reduced tensor's rows are the nonzeros of [A b] in CSC order
        prog.reduced_A.cache(keep_zeros=True)
        tens = sp.csr_matrix(prog.reduced_A.reduced_mat)
        indices, indptr, (m, _n1) = prog.reduced_A.problem_data_index
        n_a = int(indptr[n])
        self.m, self.n = int(m), n
        self.A_pattern = (indices[:n_a].astype(np.int64), indptr[:n + 1].astype(np.int64))
        b_rows = indices[n_a:]
        to_b = sp.csr_matrix((np.ones(b_rows.size), (b_rows, np.arange(b_rows.size))),
                             shape=(self.m, b_rows.size))
        blocks = {"A": -tens[:n_a], "b": to_b @ tens[n_a:], "q": sp.csr_matrix(prog.q)[:n]}
        # P: the upper triangle of cvxpy's symmetric P (Clarabel reads only that)
        if prog.reduced_P.matrix_data is not None:
            prog.reduced_P.cache(keep_zeros=True)
            p_idx, p_ptr, _shape = prog.reduced_P.problem_data_index
            cols = np.repeat(np.arange(n), np.diff(p_ptr))
            upper = p_idx <= cols
            blocks["P"] = sp.csr_matrix(prog.reduced_P.reduced_mat)[np.flatnonzero(upper)]
            self.P_pattern = (p_idx[upper].astype(np.int64),
                              np.concatenate([[0], np.cumsum(np.bincount(cols[upper],
                                                                         minlength=n))]))
        else:
            blocks["P"] = sp.csr_matrix((0, self.pvec.size))
            self.P_pattern = (np.zeros(0, np.int64), np.zeros(n + 1, np.int64))
        self._slice_of: dict[str, slice] = {}
        row = 0
        for name, blk in blocks.items():
            self._slice_of[name] = slice(row, row + blk.shape[0])
            row += blk.shape[0]
        self._map = sp.vstack(list(blocks.values()), format="csr")
        self._map.sum_duplicates()
        # Data that no parameter touches is given to Clarabel once, at construction; a solve
        # computes and updates only the entries a parameter touches (a partial update of ~60
        # of A's ~1200 nonzeros is ~10x cheaper than rewriting all of them).
        varying = self._map[:, np.delete(np.arange(self.pvec.size), const_col)]
        touched = np.diff(varying.indptr) > 0
        self._update: dict[str, tuple[np.ndarray, slice]] = {}
        rows, start = [], 0
        for name, sl in self._slice_of.items():
            idx = np.flatnonzero(touched[sl])
            if idx.size:
                self._update[name] = (idx, slice(start, start + idx.size))
                rows.append(idx + sl.start)
                start += idx.size
        self._update_map = self._map[np.concatenate(rows)] if rows else None

    def put(self, param: cp.Parameter, value) -> None:
        """Write one Parameter's value (cvxpy's column-major flattening) into ``pvec``."""
        sl = self._slices.get(param.id)
        if sl is not None:  # a Parameter the problem does not use has no column
            self.pvec[sl] = value if np.ndim(value) < 2 else np.ravel(value, order="F")

    def data(self) -> dict[str, np.ndarray]:
        """Clarabel's data for the current ``pvec``: nonzero values of P and A, dense q, b."""
        out = self._map @ self.pvec
        return {k: out[sl] for k, sl in self._slice_of.items()}

    def matrices(self, d: dict[str, np.ndarray]) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        """(P, A) as CSC matrices in the fixed sparsity pattern."""
        n, m = self.n, self.m
        P = sp.csc_matrix((d["P"], *self.P_pattern), shape=(n, n))
        A = sp.csc_matrix((d["A"], *self.A_pattern), shape=(m, n))
        return P, A

    def solve(self) -> tuple[str, np.ndarray | None, int, float]:
        """Solve with the current ``pvec``: (status, x, iterations, clarabel_ms)."""
        if self.solver is None:
            d = self.data()
            P, A = self.matrices(d)
            t0 = time.perf_counter()
            self.solver = clarabel.DefaultSolver(P, d["q"], A, d["b"], self.cones,
                                                 self.settings)
        else:
            out = self._update_map @ self.pvec if self._update_map is not None else None
            t0 = time.perf_counter()
            self.solver.update(**{k: (idx, out[sl]) for k, (idx, sl) in self._update.items()})
        sol = self.solver.solve()
        iters = int(sol.iterations)
        if str(sol.status) != "Solved" and self.robust_settings is not None:
            self.retries += 1
            self.solver.update(settings=self.robust_settings)
            sol = self.solver.solve()
            iters += int(sol.iterations)
            self.solver.update(settings=self.settings)
        ms = (time.perf_counter() - t0) * 1e3
        x = np.asarray(sol.x) if sol.x is not None and len(sol.x) else None
        return str(sol.status), x, iters, ms

    def value(self, var: cp.Variable, x: np.ndarray) -> np.ndarray:
        col = self.var_cols[var.id]
        return x[col:col + var.size]


def _cones(dims) -> list:
    cones = []
    if dims.zero:
        cones.append(clarabel.ZeroConeT(dims.zero))
    if dims.nonneg:
        cones.append(clarabel.NonnegativeConeT(dims.nonneg))
    for d in dims.soc:
        cones.append(clarabel.SecondOrderConeT(d))
    if dims.exp or dims.psd or dims.p3d or dims.pnd:
        raise ValueError("unexpected cone types in the MPC")
    return cones


def _settings(opts: dict) -> clarabel.DefaultSettings:
    st = clarabel.DefaultSettings()
    st.verbose = False
    for key, value in opts.items():
        setattr(st, key, value)
    return st


def _set_value(param: cp.Parameter, value) -> None:
    param.value = value


class LocalMpc:
    """The receding-horizon controller of one CAV: set parameters, solve, refine, fall back.

    ``solve`` never raises for a numerical failure: a failed or infeasible solve returns the
    documented fallback (the tail of the previous plan, else hard braking toward v_min) with its
    status, and the caller applies ``first_input`` as usual.
    """

    def __init__(self, vtype: str, params: Params, *, fast: bool = True) -> None:
        if vtype not in VEHICLE_TYPES:
            raise ValueError(f"unknown vehicle type {vtype!r}")
        self.vtype = vtype
        self.p = params
        self.form = _Formulation(vtype, params)
        road = params.road
        self.N = road.horizon_steps
        self.mass = params.body.mass_kg
        self.e_min_kj = 0.5 * self.mass * road.v_min_mps**2 / KJ
        self.e_max_kj = 0.5 * self.mass * road.v_max_mps**2 / KJ
        self.e_exit_kj = 0.5 * self.mass * road.v_exit_mps**2 / KJ
        sv = params.solver
        # the same tolerances for every solve; only how each Newton step is computed differs
        self.solver_opts = dict(LEAN_OPTS, max_iter=sv.max_iter, tol_gap_rel=sv.tol_gap_rel,
                                tol_gap_abs=sv.tol_gap_rel, tol_feas=sv.tol_feas)
        self.robust_opts = dict(self.solver_opts, **ROBUST_OPTS)
        self.settings = _settings(self.solver_opts)
        self.fast = fast
        self.path = (ClarabelPath(self.form.problem, self.settings,
                                  _settings(self.robust_opts)) if fast else None)
        self._put = self.path.put if fast else _set_value
        self._vars = self.form.variables()
        self._floor_kj = 0.5 * self.mass * sv.linearisation_floor_mps**2 / KJ
        self._prev: MpcResult | None = None
        self._prev_k: int | None = None

    def seed_previous_plan(self, k: int, pred_energy_j, inputs=None) -> None:
        """Make the plan of step ``k`` (its predicted E from k, [J]) the warm reference.

        Used to re-run a recorded step exactly (``signalfree replay --check``): the linearisation
        reference of step k+1 is the plan of step k shifted. ``inputs`` (N, 3) [N], if known,
        also allows the tail fallback."""
        e = np.asarray(pred_energy_j, dtype=float)
        nan = np.full(self.N, np.nan)
        self._prev = MpcResult(STATUS_OPTIMAL, StepInput(0.0), np.full(e.size, np.nan), e, nan, 0.0,
                               0.0, 0, 0, 0.0, 0.0, inputs)
        self._prev_k = k

    def reset(self) -> None:
        """Forget the previous plan (a new trip)."""
        self._prev, self._prev_k = None, None

    # -- parameters -----------------------------------------------------------------------
    def _reference(self, state: VehicleState) -> np.ndarray:
        """E reference [kJ] at positions k..k+N: the previous plan shifted, or constant speed."""
        e0 = state.energy_j / KJ
        ref = np.full(self.N + 1, max(e0, self.e_min_kj))
        if self._prev is not None and self._prev_k is not None:
            shift = state.k - self._prev_k
            prev = self._prev.pred_energy_j / KJ
            if 0 < shift <= self.N:
                tail = prev[shift:]
                ref[: tail.size] = tail
                ref[tail.size:] = tail[-1]
        ref[0] = e0
        exit_j = self.p.road.exit_step - state.k
        if 0 <= exit_j <= self.N:
            ref[max(exit_j, 1):] = self.e_exit_kj
        return np.clip(ref, self.e_min_kj, self.e_max_kj)

    def _linearise(self, ref_kj: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(τ_c, g_prev, g_next): the tangent of the true step times at the reference."""
        ds, c = self.p.road.ds_m, self.form.c_speed
        # Any tangent of the convex τ lies below it, so a floor on the reference speed keeps
        # the bounds conservative while keeping the slopes (and Clarabel's data) moderate.
        e0 = max(float(ref_kj[0]), 1e-12)  # measured, exact: never floored
        u_true = np.sqrt(c * np.maximum(ref_kj, self.e_min_kj))
        u_true[0] = math.sqrt(c * e0)
        self._zeta_ref = (2.0 / (u_true[:-1] + u_true[1:]) if self.p.solver.trapezoid_time
                          else 1.0 / u_true[:-1])
        ref_kj = np.maximum(ref_kj, self._floor_kj)
        ref_kj[0] = e0
        u = np.sqrt(c * ref_kj)
        if self.p.solver.trapezoid_time:
            S = u[:-1] + u[1:]
            tau = 2 * ds / S
            g_prev = -ds * c / (S**2 * u[:-1])
            g_next = -ds * c / (S**2 * u[1:])
        else:
            tau = ds / u[:-1]
            g_prev = -0.5 * tau / ref_kj[:-1]  # τ = Δs (c E)^-½, dτ/dE = −τ / (2E)
            g_next = np.zeros_like(tau)
        tau_c = tau - g_prev * ref_kj[:-1] - g_next * ref_kj[1:]
        tau_c[0] += g_prev[0] * ref_kj[0]  # E_0 is data: fold its term into the constant
        g_prev[0] = 0.0
        return tau_c, g_prev, g_next

    def _row_minima(self, tau_c, g_prev, g_next) -> tuple[np.ndarray, np.ndarray]:
        """Smallest values of the linearised t_rel rows (and of t_rel − k_β E) over the E box."""
        e_lo, e_hi = self._e_lo, self._e_hi
        step_min = (tau_c + np.minimum(g_prev * self._lo_prev, g_prev * self._hi_prev)
                    + np.minimum(g_next * e_lo, g_next * e_hi))
        t_min = np.cumsum(step_min)
        return t_min, t_min - self.form.k_beta * e_hi

    def _set_parameters(self, state: VehicleState, bounds: TimeBounds, tangents) -> None:
        f, road, N, put = self.form, self.p.road, self.N, self._put
        e0 = max(state.energy_j / KJ, 1e-12)
        v0 = math.sqrt(f.c_speed * e0)
        self._e0 = e0
        put(f.E0, e0)
        put(f.v0, v0)
        put(f.zeta0_lb, 1.0 / max(v0, 1e-9))
        put(f.zeta_ref, self._zeta_ref)
        n_past = min(max(state.k + 1 + N - road.exit_step, 0), N)  # E_var[j] at or past L+S
        e_lo = np.full(N, self.e_min_kj)
        e_hi = np.full(N, self.e_max_kj)
        if n_past:
            e_lo[N - n_past:] = self.e_exit_kj - EXIT_BAND_KJ
            e_hi[N - n_past:] = self.e_exit_kj + EXIT_BAND_KJ
        self._e_lo, self._e_hi = e_lo, e_hi
        self._lo_prev = np.concatenate([[0.0], e_lo[:-1]])
        self._hi_prev = np.concatenate([[0.0], e_hi[:-1]])
        put(f.E_lo, e_lo)
        put(f.E_hi, e_hi)
        margin = self.p.solver.estimate_margin_s
        t_lb = np.full(N, INACTIVE_S)
        t_beta = np.full(N, INACTIVE_S)
        rear = np.asarray(bounds.rear_t_s, dtype=float)
        have = np.isfinite(rear)
        if have.any():
            t_lb[have] = rear[have] + road.t_delta_s + margin - state.t_s
            vh = np.asarray(bounds.rear_v_mps, dtype=float)
            t_beta[have] = (rear[have] + (f.fit.a0_mps - vh[have]) / abs(road.a_min_mps2)
                            + margin - state.t_s)
        self._last_zone_row = -1  # last row with a lateral or opposite bound
        for step, bound in ((road.entry_step, bounds.lateral_exit_t_s),
                            (road.entry_step, bounds.opposite_entry_t_s),
                            (road.exit_step, bounds.opposite_exit_t_s)):
            j = step - state.k - 1
            if bound is not None and 0 <= j < N:
                t_lb[j] = max(t_lb[j], bound + margin - state.t_s)
                self._last_zone_row = max(self._last_zone_row, j)
        # An inactive row must never bind. The tangent of a slow reference can fall far below
        # zero at high E, so "inactive" is set just under the row's smallest possible value.
        # Steps after the last active row cannot matter: their tangent terms are zeroed, so
        # those rows equal the last active one (or 0 when none is active).
        active = (t_lb != INACTIVE_S) | (t_beta != INACTIVE_S)
        last = int(np.flatnonzero(active)[-1]) if active.any() else -1
        tau_c, g_prev, g_next = tangents
        tau_c, g_prev, g_next = tau_c.copy(), g_prev.copy(), g_next.copy()
        tau_c[last + 1:] = g_prev[last + 1:] = g_next[last + 1:] = 0.0
        put(f.tau_c, tau_c)
        put(f.g_prev, g_prev)
        put(f.g_next, g_next)
        lo_t, lo_beta = self._row_minima(tau_c, g_prev, g_next)
        put(f.t_lb, np.where(t_lb == INACTIVE_S, lo_t - 1.0, t_lb))
        put(f.t_beta, np.where(t_beta == INACTIVE_S, lo_beta - 1.0, t_beta))
        if self.vtype == "shev":
            sh = self.p.shev
            put(f.store_lo, min(sh.soc_min - state.soc, 0.0))
            put(f.store_hi, max(sh.soc_max - state.soc, 0.0))
            trip = self.p.weights.soc_reference == "trip"
            put(f.soc_offset, state.soc - sh.soc_initial if trip else 0.0)
        elif self.vtype == "bev":
            bev = self.p.bev
            cap_kj = bev.battery_capacity_j / KJ
            put(f.store_lo, min((bev.soc_min - state.soc) * cap_kj, 0.0))
            put(f.store_hi, max((bev.soc_max - state.soc) * cap_kj, 0.0))
        else:
            put(f.store_lo, -1.0)
            put(f.store_hi, 1.0)

    # -- solving --------------------------------------------------------------------------
    def _solve_once(self) -> tuple[str, dict | None, int, float]:
        if self.fast:
            status, x, iters, ms = self.path.solve()
            ok = status in ("Solved", "AlmostSolved") and x is not None and np.all(np.isfinite(x))
            vals = {k: self.path.value(v, x) for k, v in self._vars.items()} if ok else None
            status = (STATUS_OPTIMAL if status == "Solved" else STATUS_INACCURATE) if ok else status
        else:
            status, vals, iters, ms = self._solve_plain()
        if vals is not None:
            vals = self.form.complete(vals, self._e0)
        return status, vals, iters, ms

    def _solve_plain(self) -> tuple[str, dict | None, int, float]:
        """``problem.solve`` through cvxpy, with the fast path's settings and retry."""
        problem = self.form.problem
        t0 = time.perf_counter()
        iters = 0
        for opts in (self.solver_opts, self.robust_opts):
            try:
                problem.solve(solver=cp.CLARABEL, **opts)
            except cp.error.SolverError as exc:
                st = f"error: {exc}"
            else:
                st = problem.status
                iters += problem.solver_stats.num_iters or 0
            if st == cp.OPTIMAL:
                break
        ms = (time.perf_counter() - t0) * 1e3
        if st in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            vals = {k: np.asarray(v.value, dtype=float) for k, v in self._vars.items()}
            return (STATUS_OPTIMAL if st == cp.OPTIMAL else STATUS_INACCURATE), vals, iters, ms
        return st, None, iters, ms

    def solve(self, state: VehicleState, bounds: TimeBounds | None = None) -> MpcResult:
        t_start = time.perf_counter()
        bounds = bounds or TimeBounds.none(self.N)
        st = self.p.solver
        clarabel_ms, iters, solves = 0.0, 0, 0
        vals, status = None, "unsolved"
        ref = self._reference(state)
        for _ in range(1 + st.max_relinearisations):
            try:
                self._set_parameters(state, bounds, self._linearise(ref))
                status, vals_i, it, ms = self._solve_once()
            except (ValueError, ArithmeticError, cp.error.SolverError):  # numerical trouble
                break  # keep the best plan so far (if any)
            solves += 1
            iters += it
            clarabel_ms += ms
            if vals_i is None:
                break
            vals = vals_i
            new_ref = np.concatenate([[state.energy_j / KJ],
                                      np.clip(vals["E"], self.e_min_kj, self.e_max_kj)])
            if float(np.max(vals["sig"])) <= st.slack_tol_s and not self._far_from(ref, new_ref):
                break
            # Either the bounds need more delay than this tangent allows, or the plan met a
            # merging-zone bound far from where the tangent is accurate (the tangent
            # under-estimates the time of a slower plan, so such a plan waits longer than it
            # must, and its followers inherit the wait): re-linearise at the plan
            # (convex–concave procedure).
            ref = new_ref
        solve_ms = (time.perf_counter() - t_start) * 1e3
        if vals is None:
            result = self._fallback(state, solve_ms, clarabel_ms, iters, solves)
        else:
            result = self._result(state, vals, status, solve_ms, clarabel_ms, iters, solves)
        self._prev, self._prev_k = result, state.k
        return result

    def _far_from(self, ref_kj: np.ndarray, plan_kj: np.ndarray) -> bool:
        """Whether a plan's speeds differ from the tangent's reference by more than
        ``solver.relinearise_speed_change`` (relative) before the merging-zone bound.

        Only the lateral and opposite bounds (a wait before the merging zone) are refined:
        there a pessimistic tangent makes a plan crawl far longer than it must, and the crawl
        reaches every later CAV through its predicted times. Behind a leader the same
        pessimism is a margin against the leader braking harder than it announced."""
        last = self._last_zone_row
        if last < 0:
            return False
        floor = self._floor_kj
        v_ref = np.sqrt(np.maximum(ref_kj[1:last + 2], floor))
        v_new = np.sqrt(np.maximum(plan_kj[1:last + 2], floor))
        return bool(np.max(np.abs(v_new - v_ref) / v_ref) > self.p.solver.relinearise_speed_change)

    def _pred_times(self, state: VehicleState, energy_j: np.ndarray) -> np.ndarray:
        """True times of a speed profile (trapezoid per step, exact for constant force)."""
        v = np.sqrt(2.0 * np.maximum(energy_j, 1e-12) / self.mass)
        dt = 2.0 * self.p.road.ds_m / (v[:-1] + v[1:])
        return state.t_s + np.concatenate([[0.0], np.cumsum(dt)])

    def _result(self, state, vals, status, solve_ms, clarabel_ms, iters, solves) -> MpcResult:
        road = self.p.road
        e = np.concatenate([[state.energy_j], vals["E"] * KJ])
        zeta = vals["zeta"]
        v = np.sqrt(2.0 * np.maximum(e, 1e-12) / self.mass)
        inroad = (state.k + np.arange(self.N)) < road.exit_step
        if self.p.solver.trapezoid_time:
            gaps = zeta * 0.5 * (v[:-1] + v[1:]) - 1.0
        else:
            gaps = zeta * v[:-1] - 1.0
        relax_gap = float(np.max(gaps[inroad])) if inroad.any() else 0.0
        slack = float(np.max(vals["sig"]))
        if slack > self.p.solver.slack_tol_s:
            status = STATUS_SLACK
        elif status == STATUS_INACCURATE:
            status = STATUS_INACCURATE
        else:
            status = STATUS_OPTIMAL
        F2 = vals.get("F2", np.zeros(self.N))
        inputs = np.column_stack([vals["F1"], F2, np.minimum(vals["Fb"], 0.0)]) * KN
        first = StepInput(float(inputs[0, 0]), float(inputs[0, 1]), float(inputs[0, 2]))
        return MpcResult(status, first, self._pred_times(state, e), e, zeta, solve_ms,
                         clarabel_ms, iters, solves, relax_gap, max(slack, 0.0), inputs)

    def _fallback(self, state, solve_ms, clarabel_ms, iters, solves) -> MpcResult:
        """The tail of the previous plan if it still covers this step, else hard braking."""
        prev, road = self._prev, self.p.road
        nan = np.full(self.N, np.nan)
        if prev is not None and prev.inputs is not None and self._prev_k is not None:
            shift = state.k - self._prev_k
            if 0 < shift < self.N and prev.status not in (STATUS_FALLBACK_BRAKE,):
                inputs = np.vstack([prev.inputs[shift:],
                                    np.repeat(prev.inputs[-1:], shift, axis=0)])
                e = np.concatenate([[state.energy_j], prev.pred_energy_j[shift + 1:],
                                    np.repeat(prev.pred_energy_j[-1:], shift)])
                first = StepInput(*map(float, inputs[0]))
                return MpcResult(STATUS_FALLBACK_TAIL, first, self._pred_times(state, e), e,
                                 nan, solve_ms, clarabel_ms, iters, solves, 0.0, 0.0, inputs)
        # hard braking at the tyre limit toward v_min, then holding v_min
        brake = self.mass * road.a_min_mps2
        a_e, b_e = energy_step_coefficients(self.p)
        fr = self.p.body.rolling_force_n
        e = np.empty(self.N + 1)
        e[0] = state.energy_j
        e_min = self.e_min_kj * KJ
        for j in range(self.N):  # the plant's braking, resistances included
            e[j + 1] = max(a_e * e[j] + b_e * (brake - fr), e_min)
        inputs = np.zeros((self.N, 3))
        inputs[:, 2] = brake
        first = StepInput(0.0, 0.0, brake)
        return MpcResult(STATUS_FALLBACK_BRAKE, first, self._pred_times(state, e), e, nan,
                         solve_ms, clarabel_ms, iters, solves, 0.0, 0.0, inputs)
