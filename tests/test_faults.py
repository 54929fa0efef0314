"""[[fault]] entries (launch/faults.py): vehicle and node targets, and their bad input."""

from __future__ import annotations

import json

import pytest

from signalfree.common.errors import ConfigError
from signalfree.launch.faults import Fault, parse_faults

VIDS = ["v01", "v02"]


def parse(*entries):
    return parse_faults(list(entries), VIDS, where="s.toml")


def test_a_coordinator_fault_restarts_by_default_and_may_repeat():
    faults = parse({"kind": "kill", "target": "coordinator", "at_s": 3},
                   {"kind": "kill", "target": "coordinator", "at_s": 5, "restart": False},
                   {"kind": "kill", "target": "v01", "at_s": 1.5})
    assert faults == (Fault("kill", "coordinator", 3.0, True),
                      Fault("kill", "coordinator", 5.0, False), Fault("kill", "v01", 1.5))
    assert [f.on_node for f in faults] == [True, True, False]
    assert faults[0].to_dict() == {"kind": "kill", "target": "coordinator", "at_s": 3.0,
                                   "restart": True}
    assert faults[2].to_dict() == {"kind": "kill", "target": "v01", "at_s": 1.5,
                                   "restart": False}


@pytest.mark.parametrize("entry, message", [
    ({"kind": "kill", "target": "coordinator", "at_s": 1, "restart": "yes"}, "true or false"),
    ({"kind": "kill", "target": "coordinator", "at_s": -1}, "at_s must be"),
    ({"kind": "kill", "target": "v01", "at_s": 1, "restart": True}, "must be false"),
    ({"kind": "kill", "target": "v09", "at_s": 1}, "not a vehicle"),
])
def test_bad_faults_are_one_clear_line(entry, message):
    with pytest.raises(ConfigError, match=message):
        parse(entry)


def test_a_coordinator_fault_under_a_reordering_policy_exits_2(tmp_path, capsys):
    from signalfree.launch.cli import main

    scenario = tmp_path / "s.toml"
    scenario.write_text('n_vehicles = 3\n[[fault]]\nkind = "kill"\ntarget = "coordinator"\n'
                        'at_s = 1.0\n')
    code = main(["run", "--scenario", str(scenario), "--order", "mindelay", "--print-config"])
    assert code == 2
    assert "needs --order fifo" in capsys.readouterr().err
    assert main(["run", "--scenario", str(scenario), "--print-config"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["faults"] == [{"kind": "kill", "target": "coordinator", "at_s": 1.0,
                                  "restart": True}]
