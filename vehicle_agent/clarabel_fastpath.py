"""A persistent Clarabel solver for a DPP cvxpy problem, updated in place from Parameter values.

cvxpy canonicalises the problem once (``get_problem_data``); :class:`ClarabelPath` then keeps
one ``clarabel.DefaultSolver`` for the problem's life. Each solve writes the Parameter values
into a parameter vector (``put``), maps it by one sparse product to the entries of Clarabel's
data (P, q, A, b) that a Parameter touches, and hands only those to ``DefaultSolver.update``
(a partial update). It reads cvxpy internals (``ParamConeProg``'s reduced tensors and their
``problem_data_index``), which is why cvxpy and clarabel are pinned in ``pyproject.toml``;
``tests/test_mpc_fastpath.py`` checks its data against cvxpy's own ``apply_parameters`` and its
persistent solves against fresh ones.

The settings must have Clarabel's presolve off (``presolve_enable = False``), which keeps
``DefaultSolver.update`` available.

Use::

    path = ClarabelPath(problem, clarabel_settings(opts), clarabel_settings(robust_opts))
    for param in problem.parameters():      # every solve: every Parameter, then solve
        path.put(param, value_of(param))
    status, x, iterations, clarabel_ms = path.solve()   # Clarabel's status string
    e_kj = path.value(energy_variable, x)
"""

from __future__ import annotations

import time

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy.lin_ops.lin_op import CONSTANT_ID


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
        n = prog.x.size
        const_col = prog.param_id_to_col[CONSTANT_ID]
        self.pvec = np.zeros(prog.total_param_size + 1)
        self.pvec[const_col] = 1.0
        self._const_col = const_col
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

    def reset(self) -> None:
        """Forget the solver and every parameter value: the next solve is what a new path's
        first would be (a new Clarabel solver on the data then written)."""
        self.solver = None
        const = self.pvec[self._const_col]
        self.pvec[:] = 0.0
        self.pvec[self._const_col] = const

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
            self.solver.update(settings=self.robust_settings)
            sol = self.solver.solve()
            iters += int(sol.iterations)
            self.solver.update(settings=self.settings)
        ms = (time.perf_counter() - t0) * 1e3
        x = np.asarray(sol.x) if sol.x is not None and len(sol.x) else None
        return str(sol.status), x, iters, ms

    def value(self, var: cp.Variable, x: np.ndarray) -> np.ndarray:
        """The entries of ``x`` (a solution) that are ``var``."""
        col = self.var_cols[var.id]
        return x[col:col + var.size]


def _cones(dims) -> list:
    """Clarabel's cones for cvxpy's cone dimensions (zero, nonnegative, second-order only)."""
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


def clarabel_settings(opts: dict) -> clarabel.DefaultSettings:
    """Clarabel settings from a dict of its fields (as cvxpy's ``solve`` takes them),
    quiet."""
    st = clarabel.DefaultSettings()
    st.verbose = False
    for key, value in opts.items():
        setattr(st, key, value)
    return st
