"""The safety verdict on APPLIED trajectories, independent of any controller code.

Input: one :class:`Trajectory` per CAV — what the plant did, at grid positions s = k·Δs —
with its crossing order (1 = first) and direction of travel. :func:`check` returns a
:class:`Verdict` with ``violations`` (the run is unsafe) and ``warnings`` (the run is safe but
something the paper's model promises does not hold), each a list of :class:`Finding`.
``docs/scenarios.md`` ("The safety verdict") defines every kind.

Use::

    from signalfree.launch.analysis.safety import Trajectory, check
    trajs = [Trajectory(vid, order, direction, vtype, k, t_s, v_mps, soc), ...]
    verdict = check(trajs, params.road, soc_bounds={"shev": (0.4, 0.8), "bev": (0.1, 0.95)})
    verdict.ok                       # no violation
    for f in verdict.violations: print(f.message)
    verdict.to_dict()                # JSON-able summary

Violations: ``rear_end`` (same-lane time gap below t_δ), ``lateral`` (perpendicular CAVs in
the merging zone at once), ``order`` (merging-zone entry out of crossing order),
``non_finite`` (a NaN/inf time or speed: nothing could be checked there, so it counts as
unsafe). Warnings: ``speed_gap``, ``opposite_order``, ``speed_bounds``, ``exit_speed``,
``soc_bounds``, ``time_step``, ``missing_steps``, ``incomplete``.

One finding per pair (or per vehicle) and kind, at its worst grid position; the message says
how many positions break the rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
from signalfree.common.params import RoadParams
from signalfree.common.vocabulary import DIRECTIONS

_AXIS = {"N": 0, "S": 0, "E": 1, "W": 1}  # N/S opposite, E/W opposite, N/S ⟂ E/W

VIOLATION_KINDS = ("rear_end", "lateral", "order", "non_finite", "duplicate_order")
WARNING_KINDS = ("speed_gap", "opposite_order", "speed_bounds", "exit_speed", "soc_bounds",
                 "time_step", "missing_steps", "incomplete")
# The unit of each kind's margin: the kinds above, then those the assessment finds in the
# plans and the log (launch/analysis/assessment.py), so Finding.unit knows every kind.
UNITS = {"rear_end": "s", "speed_gap": "s", "lateral": "s", "order": "s",
         "non_finite": "samples", "duplicate_order": "", "opposite_order": "s",
         "speed_bounds": "m/s", "exit_speed": "m/s", "soc_bounds": "", "time_step": "(relative)",
         "missing_steps": "steps", "incomplete": "m",
         "unchecked": "", "relax_gap": "", "slack": "s", "fallback": "steps", "no_plans": "",
         "not_in_scenario": "", "undecodable": "messages", "duplicate_plans": "messages",
         "cost": ""}


def _frozen_array(values: Any, dtype: Any, name: str, vid: str) -> np.ndarray:
    arr = np.array(values, dtype=dtype, copy=True)
    if arr.ndim != 1:
        raise ValueError(f"trajectory {vid}: {name} must be one-dimensional")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Trajectory:
    """What one CAV did: time and speed at grid indices ``k`` (position k·Δs), increasing."""

    vid: str
    order: int  # crossing order, 1 = first
    direction: str  # "N" | "S" | "E" | "W"
    vtype: str  # "shev" | "cv" | "bev"
    k: np.ndarray  # grid indices, strictly increasing (int)
    t_s: np.ndarray  # time at each k [s]
    v_mps: np.ndarray  # speed at each k [m/s]
    soc: np.ndarray | None = None  # battery SOC at each k (None: no battery)

    def __post_init__(self) -> None:
        if self.direction not in DIRECTIONS:
            raise ValueError(f"trajectory {self.vid}: direction must be one of {DIRECTIONS}")
        if isinstance(self.order, bool) or not isinstance(self.order, (int, np.integer)):
            raise ValueError(f"trajectory {self.vid}: order must be an integer")
        object.__setattr__(self, "order", int(self.order))
        k = np.asarray(self.k)
        if k.size and not np.issubdtype(k.dtype, np.integer):
            if not np.all(k == np.round(k)):
                raise ValueError(f"trajectory {self.vid}: k must hold integers")
        object.__setattr__(self, "k", _frozen_array(k, np.int64, "k", self.vid))
        object.__setattr__(self, "t_s", _frozen_array(self.t_s, float, "t_s", self.vid))
        object.__setattr__(self, "v_mps", _frozen_array(self.v_mps, float, "v_mps", self.vid))
        if self.soc is not None:
            object.__setattr__(self, "soc", _frozen_array(self.soc, float, "soc", self.vid))
        n = self.k.size
        if n == 0:
            raise ValueError(f"trajectory {self.vid}: empty")
        if self.t_s.size != n or self.v_mps.size != n or (self.soc is not None
                                                          and self.soc.size != n):
            raise ValueError(f"trajectory {self.vid}: k, t_s, v_mps (and soc) differ in length")
        if np.any(np.diff(self.k) <= 0):
            raise ValueError(f"trajectory {self.vid}: k must be strictly increasing")

    def time_at(self, step: int) -> float | None:
        """t at grid index ``step``, or None if it was not recorded there."""
        j = np.searchsorted(self.k, step)
        return float(self.t_s[j]) if j < self.k.size and self.k[j] == step else None


@dataclass(frozen=True)
class Finding:
    """One broken rule: ``margin`` is how far inside the rule it is (negative = broken by)."""

    kind: str
    vid: str  # the CAV that breaks it (for pairs: the later one in crossing order)
    other_vid: str | None  # the other CAV of a pair
    k: int | None  # grid index of the worst point
    position_m: float | None  # k·Δs [m]
    margin: float  # how far inside the rule, in its unit (docs/scenarios.md); < 0 = broken
    message: str

    @property
    def unit(self) -> str:
        """The unit of :attr:`margin` ("" for a pure number or a count of its own)."""
        return UNITS.get(self.kind, "")

    def to_dict(self) -> dict[str, Any]:
        margin = self.margin if np.isfinite(self.margin) else None  # strict JSON has no inf
        return {"kind": self.kind, "vid": self.vid, "other_vid": self.other_vid, "k": self.k,
                "position_m": self.position_m, "margin": margin, "unit": self.unit,
                "message": self.message}


@dataclass(frozen=True)
class Verdict:
    violations: list[Finding] = field(default_factory=list)
    warnings: list[Finding] = field(default_factory=list)
    n_vehicles: int = 0

    @property
    def ok(self) -> bool:
        return not self.violations

    def counts(self) -> dict[str, int]:
        """Number of findings of each kind (violations and warnings), zero ones included."""
        out = {kind: 0 for kind in VIOLATION_KINDS + WARNING_KINDS}
        for f in list(self.violations) + list(self.warnings):
            out[f.kind] = out.get(f.kind, 0) + 1
        return out

    def summary(self) -> str:
        head = "SAFE" if self.ok else "UNSAFE"
        nonzero = ", ".join(f"{k} {n}" for k, n in self.counts().items() if n)
        return (f"{head}: {len(self.violations)} violation(s), {len(self.warnings)} warning(s) "
                f"over {self.n_vehicles} CAVs" + (f" ({nonzero})" if nonzero else ""))

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "n_vehicles": self.n_vehicles, "counts": self.counts(),
                "violations": [f.to_dict() for f in self.violations],
                "warnings": [f.to_dict() for f in self.warnings]}


class _Report:
    def __init__(self, ds_m: float) -> None:
        self.ds_m = ds_m
        self.violations: list[Finding] = []
        self.warnings: list[Finding] = []

    def add(self, severe: bool, kind: str, vid: str, other: str | None, k: int | None,
            margin: float, message: str) -> None:
        pos = None if k is None else float(k * self.ds_m)
        f = Finding(kind, vid, other, None if k is None else int(k), pos, float(margin), message)
        (self.violations if severe else self.warnings).append(f)


def _common(a: Trajectory, b: Trajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grid indices both recorded, and the indices into a and b."""
    ks, ia, ib = np.intersect1d(a.k, b.k, assume_unique=True, return_indices=True)
    return ks, ia, ib


def _worst(report: _Report, severe: bool, kind: str, vid: str, other: str | None,
           ks: np.ndarray, margins: np.ndarray, tol: float, text: str, unit: str) -> None:
    """Report the worst of ``margins`` (one per k) if any is below −tol."""
    bad = margins < -tol
    if not np.any(bad):
        return
    j = int(np.argmin(margins))
    n_bad = int(np.count_nonzero(bad))
    where = f"k={int(ks[j])} (s={ks[j] * report.ds_m:g} m)"
    more = (f", {n_bad} positions in all (k {int(ks[bad][0])}..{int(ks[bad][-1])})"
            if n_bad > 1 else "")
    who = vid if other is None else f"{vid} behind {other}"
    report.add(severe, kind, vid, other, int(ks[j]), float(margins[j]),
               f"{who}: {text} at {where}, margin {margins[j]:.6g}{unit}{more}")


def check(trajectories: Sequence[Trajectory], road: RoadParams, *, warnings: bool = True,
          time_tol_s: float = 1e-6, speed_tol_mps: float = 1e-6, exit_rel_tol: float = 1e-3,
          dt_rel_tol: float = 1e-3, soc_bounds: Mapping[str, tuple[float, float]] | None = None,
          soc_tol: float = 1e-6) -> Verdict:
    """The safety verdict of a set of applied trajectories.

    Tolerances (a rule is broken only by more than its tolerance):
    ``time_tol_s`` (1e-6 s) on every time comparison; ``speed_tol_mps`` (1e-6 m/s) on the
    speed bounds; ``exit_rel_tol`` (1e-3): |v(L+S) − v̄| may be up to this fraction of v̄;
    ``dt_rel_tol`` (1e-3): |Δt − 2Δs/(v_k + v_{k+1})| may be up to this fraction of the
    latter; ``soc_tol`` (1e-6) on the SOC bounds. ``soc_bounds`` maps a vtype to its
    (soc_min, soc_max); types not in it, or trajectories without SOC, are not checked.
    ``warnings=False`` skips every warning check (the violations are the same).
    """
    trajs = list(trajectories)
    vids = [t.vid for t in trajs]
    if len(set(vids)) != len(vids):
        raise ValueError("check: duplicate vids among the trajectories")
    rep = _Report(road.ds_m)
    # duplicate_order: two CAVs given one crossing order is a violation of its own; the CAVs
    # sharing it are ranked by their first recorded time (then vid), so the rest can still be
    # checked in an order that is total.
    by_order: dict[int, list[Trajectory]] = {}
    for t in trajs:
        by_order.setdefault(t.order, []).append(t)
    for order, group in sorted(by_order.items()):
        if len(group) > 1:
            names = [t.vid for t in sorted(group, key=lambda t: (float(t.t_s[0]), t.vid))]
            rep.add(True, "duplicate_order", names[1], names[0], None, math.nan,
                    f"{', '.join(names)} all have crossing order {order}")
    rank = {t.vid: i for i, t in enumerate(
        sorted(trajs, key=lambda t: (t.order, float(t.t_s[0]), t.vid)), start=1)}
    orders = [rank[t.vid] for t in trajs]
    a_brake = abs(road.a_min_mps2)
    k_in, k_out = road.entry_step, road.exit_step

    # non_finite: a NaN compares False everywhere, so it would pass every check silently.
    for tr in trajs:
        bad = ~(np.isfinite(tr.t_s) & np.isfinite(tr.v_mps))
        if np.any(bad):
            j = int(np.argmax(bad))
            rep.add(True, "non_finite", tr.vid, None, int(tr.k[j]), -float(np.count_nonzero(bad)),
                    f"{tr.vid}: non-finite time or speed at k={int(tr.k[j])} "
                    f"({int(np.count_nonzero(bad))} samples); those samples are not checked")

    def finite(tr: Trajectory) -> np.ndarray:
        return np.isfinite(tr.t_s) & np.isfinite(tr.v_mps)

    # (1) rear-end (and the speed-dependent gap warning), consecutive same-lane pairs.
    for d in DIRECTIONS:
        lane = sorted((t for t in trajs if t.direction == d), key=lambda t: t.order)
        for h, i in zip(lane, lane[1:]):
            ks, ih, ii = _common(h, i)
            ok = finite(h)[ih] & finite(i)[ii]
            ks, ih, ii = ks[ok], ih[ok], ii[ok]
            if ks.size == 0:
                continue
            gap = i.t_s[ii] - h.t_s[ih]
            _worst(rep, True, "rear_end", i.vid, h.vid, ks, gap - road.t_delta_s, time_tol_s,
                   f"time gap below t_δ = {road.t_delta_s:g} s", " s")
            if warnings:
                need = (i.v_mps[ii] - h.v_mps[ih]) / a_brake
                _worst(rep, False, "speed_gap", i.vid, h.vid, ks, gap - need, time_tol_s,
                       "time gap below (v_i − v_h)/|a_min|", " s")

    # Merging-zone times. Without a record at L+S the CAV is taken to occupy the zone from
    # t(L) until its last record (a lower bound on its stay); "incomplete" warns of it.
    n = len(trajs)
    t_in = np.full(n, np.nan)
    t_out = np.full(n, np.nan)
    exit_known = np.zeros(n, dtype=bool)
    for j, tr in enumerate(trajs):
        good = finite(tr)
        ti = tr.time_at(k_in)
        if ti is not None and np.isfinite(ti):
            t_in[j] = ti
            to = tr.time_at(k_out)
            if to is not None and np.isfinite(to):
                t_out[j], exit_known[j] = to, True
            else:
                t_out[j] = float(np.max(tr.t_s[good & (tr.k >= k_in)]))
    order_arr = np.array(orders)
    axis = np.array([_AXIS[t.direction] for t in trajs])
    has = np.isfinite(t_in)
    pair = has[:, None] & has[None, :]
    later = order_arr[:, None] > order_arr[None, :]  # [i, z]: i crosses after z

    # (2) lateral: every perpendicular pair, intervals [t(L), t(L+S)] must not overlap.
    sep = np.maximum(t_in[:, None] - t_out[None, :], t_in[None, :] - t_out[:, None])
    lat = pair & later & (axis[:, None] != axis[None, :]) & (sep < -time_tol_s)
    for i, z in zip(*np.nonzero(lat)):
        rep.add(True, "lateral", trajs[i].vid, trajs[z].vid, k_in, float(sep[i, z]),
                f"{trajs[i].vid} and {trajs[z].vid} (perpendicular) are in the merging zone "
                f"together for {-sep[i, z]:.6g} s: [{t_in[i]:.6g}, {t_out[i]:.6g}] s vs "
                f"[{t_in[z]:.6g}, {t_out[z]:.6g}] s")

    # (3) order: t(L) must follow the crossing order, for every pair.
    d_in = t_in[:, None] - t_in[None, :]
    bad_order = pair & later & (d_in < -time_tol_s)
    for i, z in zip(*np.nonzero(bad_order)):
        rep.add(True, "order", trajs[i].vid, trajs[z].vid, k_in, float(d_in[i, z]),
                f"{trajs[i].vid} (order {trajs[i].order}) enters the merging zone {-d_in[i, z]:.6g} s "
                f"before {trajs[z].vid} (order {trajs[z].order})")

    if warnings:
        # opposite_order: exit order of opposite pairs. (Their entry order is "order" above.)
        both_out = exit_known[:, None] & exit_known[None, :]
        dcode = np.array([DIRECTIONS.index(t.direction) for t in trajs])
        opp = (axis[:, None] == axis[None, :]) & (dcode[:, None] != dcode[None, :])
        d_out = t_out[:, None] - t_out[None, :]
        bad_opp = both_out & later & opp & (d_out < -time_tol_s)
        for i, z in zip(*np.nonzero(bad_opp)):
            rep.add(False, "opposite_order", trajs[i].vid, trajs[z].vid, k_out, float(d_out[i, z]),
                    f"{trajs[i].vid} (order {trajs[i].order}) leaves the merging zone "
                    f"{-d_out[i, z]:.6g} s before the opposite {trajs[z].vid} "
                    f"(order {trajs[z].order})")
        v_bar = road.v_exit_mps
        for tr in trajs:
            good = finite(tr)
            ks, v = tr.k[good], tr.v_mps[good]
            if ks.size:
                margin = np.minimum(v - road.v_min_mps, road.v_max_mps - v)
                _worst(rep, False, "speed_bounds", tr.vid, None, ks, margin, speed_tol_mps,
                       f"speed outside [{road.v_min_mps:g}, {road.v_max_mps:g}] m/s", " m/s")
            j_out = np.nonzero(ks == k_out)[0]
            if j_out.size:
                err = abs(float(v[j_out[0]]) - v_bar)
                if err > exit_rel_tol * v_bar:
                    rep.add(False, "exit_speed", tr.vid, None, k_out, exit_rel_tol * v_bar - err,
                            f"{tr.vid}: exit speed {v[j_out[0]]:.6g} m/s, required {v_bar:g} "
                            f"± {exit_rel_tol * v_bar:.3g} m/s")
            if soc_bounds is not None and tr.soc is not None and tr.vtype in soc_bounds:
                lo, hi = soc_bounds[tr.vtype]
                ok = np.isfinite(tr.soc)
                margin = np.where(ok, np.minimum(tr.soc - lo, hi - tr.soc), -np.inf)
                _worst(rep, False, "soc_bounds", tr.vid, None, tr.k, margin, soc_tol,
                       f"SOC outside [{lo:g}, {hi:g}] (or not finite)", "")
            # time_step: consecutive grid steps only; a gap in k is "missing_steps".
            step = np.diff(tr.k)
            gaps = np.nonzero(step != 1)[0]
            if gaps.size:
                j = int(gaps[0])
                rep.add(False, "missing_steps", tr.vid, None, int(tr.k[j]), -float(step[j] - 1),
                        f"{tr.vid}: {int(np.sum(step[gaps] - 1))} grid positions missing, first "
                        f"after k={int(tr.k[j])}")
            cons = (step == 1) & good[:-1] & good[1:]
            if np.any(cons):
                vsum = tr.v_mps[:-1] + tr.v_mps[1:]
                dt = np.diff(tr.t_s)
                with np.errstate(divide="ignore", invalid="ignore"):
                    expect = 2.0 * road.ds_m / vsum
                    rel = np.abs(dt - expect) / expect
                rel = np.where(cons & (vsum > 0), rel, np.where(cons, np.inf, 0.0))
                _worst(rep, False, "time_step", tr.vid, None, tr.k[:-1], dt_rel_tol - rel, 0.0,
                       "time of the step to k+1 differs from 2Δs/(v_k + v_k+1) by more "
                       f"than {dt_rel_tol:g} (relative)", " (relative)")
            if tr.k[0] != 0 or tr.k[-1] < k_out:
                rep.add(False, "incomplete", tr.vid, None, int(tr.k[-1]),
                        float(min(0, -tr.k[0]) + min(0, tr.k[-1] - k_out)) * road.ds_m,
                        f"{tr.vid}: recorded from k={int(tr.k[0])} to k={int(tr.k[-1])}, "
                        f"not the whole trip k=0..{k_out}")

    key = {kind: i for i, kind in enumerate(VIOLATION_KINDS + WARNING_KINDS)}

    def sort_key(f: Finding) -> tuple:
        return (key.get(f.kind, len(key)), rank.get(f.vid, 0), -1 if f.k is None else f.k)

    return Verdict(sorted(rep.violations, key=sort_key), sorted(rep.warnings, key=sort_key),
                   n_vehicles=n)
