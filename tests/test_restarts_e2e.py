"""The launcher restarts a killed recorder, and the summary says exactly what the log lacks.

Slow: a 20-CAV multi-process run. The kill is event-triggered: once the log on disk holds
100 plans (``RunConfig.kill_recorder_at_plans``, read with the truncated-log reader).
"""

from __future__ import annotations

import pytest

from signalfree.common.keys import RunKeys

from test_run_e2e import P, plans_of, run

pytestmark = pytest.mark.slow


def test_a_killed_recorder_is_restarted_and_the_summary_says_what_the_log_lacks(tmp_path):
    sc, out, summary, code = run(tmp_path, 4, n=20, name="restart", kill_recorder_at_plans=100,
                                 recorder_flush_interval_s=0.1)
    kill = summary["_stats"]["killed_recorder"]
    assert kill["killed"], kill
    assert summary["run"]["recorder"]["restarts"] == 1
    assert summary["run"]["recorder"]["exitcodes"] == [-9, 0]
    assert summary["log_parts"] == 2 and summary["log_truncated"]  # part 0 was cut off
    plans = plans_of(out)
    assert {tuple(vk) for vk in kill["plans_on_disk"]} <= {
        (m.vid, m.k) for ms in plans.values() for m in ms}  # nothing on disk was lost
    assert summary["safety"]["ok"]
    # the plans the log lacks, counted from the log itself, are exactly what the summary says
    keys = RunKeys(summary["run"]["run_id"])
    trip = P.road.exit_step + 1
    lacking = {keys.plan(v.vid): trip - len({m.k for m in plans.get(v.vid, [])})
               for v in sc.vehicles}
    said = {t: n for t, n in summary["log_lacks"].items() if t.endswith("/plan")}
    assert said == {t: n for t, n in lacking.items() if n}
    assert code == (3 if summary["log_lacks"] else 0)  # an incomplete log: exit code 3
