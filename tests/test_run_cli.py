"""``signalfree run``: arguments, configuration, bad input, and a short real-time run."""

import json

import pytest

from signalfree.launch.cli import main


def test_print_config_shows_loopback_zenoh_without_multicast(capsys):
    assert main(["run", "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["mode"] == "deterministic"
    assert len(cfg["scenario"]["vehicles"]) == 20
    for node in cfg["zenoh"].values():
        assert node["scouting"]["multicast"]["enabled"] is False
        endpoints = node.get("listen", {}).get("endpoints", []) + node.get(
            "connect", {}).get("endpoints", [])
        assert endpoints and all(e.startswith("tcp/127.0.0.1:") for e in endpoints)


@pytest.mark.parametrize("argv, needle", [
    (["run", "--vehicles", "0"], "--vehicles"),
    (["run", "--rate", "-5"], "--rate"),
    (["run", "--realtime", "0"], "--realtime"),
    (["run", "--price", "1999-01"], "1999-01"),
    (["run", "--timeout", "-1"], "--timeout"),
    (["run", "--foxglove", "99999"], "--foxglove"),
    (["run", "--vehicles", "1000000"], "--vehicles"),
    (["run", "--params", "."], "."),
    (["run", "--out", "no/such/folder/x.mcap"], "no such folder"),
    (["run", "--out", "."], "directory"),
    (["run", "--duration", "0"], "--duration"),
    (["run", "--duration", "-60"], "--duration"),
    (["run", "--duration", "nan"], "--duration"),
    (["run", "--duration", "60", "--vehicles", "10"], "--duration"),
    (["run", "--start-lead", "-1"], "--start-lead"),
    (["run", "--duration", "1e12"], "--duration"),
])
def test_bad_arguments_exit_2_with_a_clear_line(capsys, argv, needle):
    assert main(argv + ["--print-config"]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_a_taken_foxglove_port_exits_2_before_any_agent_starts(tmp_path, capsys):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        code = main(["run", "--foxglove", str(port), "--out", str(tmp_path / "x.mcap"),
                     "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and f"--foxglove {port}" in err and "Traceback" not in err
    assert not (tmp_path / "x.mcap").exists()  # nothing ran, not even the recorder


def test_unknown_key_in_params_or_scenario_exits_2(tmp_path, capsys):
    bad = tmp_path / "p.toml"
    bad.write_text("[road]\nspeed_limit = 3\n")
    assert main(["run", "--params", str(bad), "--print-config"]) == 2
    assert "speed_limit" in capsys.readouterr().err
    sc = tmp_path / "s.toml"
    sc.write_text("seed = 1\nflavour = 'x'\n")
    assert main(["run", "--scenario", str(sc), "--print-config"]) == 2
    assert "flavour" in capsys.readouterr().err


def test_existing_log_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "x.mcap"
    out.write_bytes(b"keep me")
    assert main(["run", "--out", str(out), "--print-config"]) == 2
    assert out.read_bytes() == b"keep me"


@pytest.mark.slow
def test_realtime_run_is_safe(tmp_path, capsys):
    out = tmp_path / "rt.mcap"
    code = main(["run", "--vehicles", "4", "--realtime", "4", "--out", str(out), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["safety"]["ok"]
    assert summary["run"]["mode"] == "wall" and summary["vehicles"] == 4


def test_duration_samples_every_arrival_before_it(capsys):
    assert main(["run", "--duration", "120", "--rate", "700", "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    arrivals = [v["arrival_s"] for v in cfg["scenario"]["vehicles"]]
    assert max(arrivals) < 120.0 and len(arrivals) > 60  # ~93 expected at 4 x 700 veh/h
    assert cfg["sources"]["scenario.n_vehicles"] == "cli --duration"


def test_duration_with_a_scenario_file_is_an_error(tmp_path, capsys):
    sc = tmp_path / "s.toml"
    sc.write_text("n_vehicles = 4\n")
    assert main(["run", "--scenario", str(sc), "--duration", "60", "--print-config"]) == 2
    err = capsys.readouterr().err
    assert "--duration" in err and "--scenario" in err and "Traceback" not in err
