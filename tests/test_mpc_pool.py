"""``inprocess.MpcPool``: a run on renewed MPCs is bit for bit a run on new ones.

The study's workers reuse the MPCs of one parameter set from run to run (``study/runs.py``);
the pool is only a saving if nothing of a previous trip (plan, solver, parameter values)
reaches the next.
"""

from __future__ import annotations

from signalfree.common.params import Params
from signalfree.common.scenario import generate
from signalfree.launch.inprocess import MpcPool, run_inprocess

P = Params()


def applied(result):
    """Everything of a run's plans that must be reproducible (not solve_ms, pid)."""
    return {vid: [(m.k, m.t, m.v, m.fuel_g, m.elec_J, m.soc, m.pred_t, m.pred_E, m.status,
                   m.used, m.relax_gap, m.slack_s) for m in sorted(ms, key=lambda m: m.k)]
            for vid, ms in result.plans.items()}


def test_runs_on_renewed_mpcs_are_bit_identical_to_runs_on_new_ones():
    first = generate(4, 700, 1, "mixed", P.road, P.body)
    second = generate(4, 700, 2, "mixed", P.road, P.body)
    pool = MpcPool()
    run_inprocess(first, P, mpc_pool=pool)
    assert pool.built == 4 and pool.reused == 0
    again = run_inprocess(second, P, mpc_pool=pool)
    assert pool.reused > 0  # the second run took MPCs the first one solved with
    assert applied(again) == applied(run_inprocess(second, P))


def test_another_parameter_set_builds_its_own():
    scenario = generate(1, 700, 1, "shev", P.road, P.body)
    pool = MpcPool()
    run_inprocess(scenario, P, mpc_pool=pool)
    other = P.replace(weights={"time_per_s": 8.0})
    run_inprocess(scenario, other, mpc_pool=pool)
    assert (pool.built, pool.reused) == (2, 0)
