"""The options that choose a run's crossing-order policy and entry rule: the coordinator node
command's ``--order``, ``--entry-rule`` on every command that builds a scenario, the run summary
line, and ``compare --entry-rules``."""

import pytest

from signalfree.launch import cli, configuration
from signalfree.launch.analysis.summary import format_summary

from conftest import run_cli

ENDPOINT = "tcp/127.0.0.1:7447"
COORDINATOR = ("coordinator", "--endpoint", ENDPOINT, "--run-id", "r1")


def coordinator_config(*argv):
    parser, _ = cli.build_parser("coordinator")
    module = __import__("signalfree.launch.cmd_coordinator", fromlist=["_"])
    args = parser.parse_args([*COORDINATOR, *argv])
    return module.coordinator_config(args, configuration.from_args(args))


def test_the_coordinator_node_takes_the_order_and_the_road():
    assert coordinator_config().order == "fifo"
    c = coordinator_config("--order", "mindelay", "--set", "road.t_delta_s=1.5")
    assert c.order == "mindelay" and c.roster is not None
    assert c.road["t_delta_s"] == 1.5  # the policy's zone model gets the run's road
    assert c.lane_margin_s == 0.5  # and the lane margin of the paper's entry rule ...
    assert coordinator_config("--entry-rule", "plan").lane_margin_s == 0.05  # ... or μ


@pytest.mark.parametrize("argv,says", [
    (("--order", "best"), "invalid choice: 'best'"),
    (("--order", "mindelay", "--realtime"), "needs the deterministic mode"),
    (("--entry-rule", "soon"), "invalid choice: 'soon'"),
])
def test_bad_order_options_exit_2_with_one_line(capsys, argv, says):
    code, out, err = run_cli(capsys, *COORDINATOR, *argv, "--print-config")
    assert code == 2 and says in err and "Traceback" not in err


def test_entry_rule_flag_is_the_scenarios_and_recorded_with_its_source(capsys):
    import json

    code, out, _ = run_cli(capsys, "run", "--entry-rule", "plan", "--print-config")
    cfg = json.loads(out)
    assert code == 0 and cfg["scenario"]["entry_rule"] == "plan"
    assert cfg["sources"]["scenario.entry_rule"] == "cli --entry-rule"
    # admitted at arrival: the agents decide the holds
    assert all(v["admit_s"] - v["arrival_s"] < 1e-2 for v in cfg["scenario"]["vehicles"])
    code, _, err = run_cli(capsys, "compare", "--entry-rules", "delay,soon", "--no-sumo")
    assert code == 2 and "unknown entry rule soon" in err


def test_the_run_summary_names_the_policy_and_the_entry_rule():
    summary = {"vehicles": 1, "completed": 1, "incomplete": [], "mean_travel_time_s": 12.0,
               "mean_entry_delay_s": 0.0, "mean_control_zone_s": 12.0, "price_period": "p",
               "by_type": {}, "solve_ms_p50": 1.0, "solve_ms_p99": 2.0, "status_counts": {},
               "max_relax_gap": 0.0, "max_slack_s": 0.0, "max_step_time_error_s": 0.0,
               "delayed_entries": [], "dropped_messages": {},
               "safety": {"ok": True, "violations": [], "warnings": []}}
    assert "crossing order" not in format_summary(summary)
    text = format_summary({**summary, "order": "mindelay", "entry_rule": "plan"})
    assert "crossing order: mindelay; entry rule: plan" in text.splitlines()[1]
