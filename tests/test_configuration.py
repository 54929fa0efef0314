"""The one run configuration (launch/configuration.py): every entry point resolves a scenario
file's [params] the same way, the precedence, the --scenario/traffic-flag conflict, bad files."""

import json
from pathlib import Path

import pytest
from signalfree.common.errors import ConfigError, UnknownKeyError
from signalfree.common.params import Params
from signalfree.common.scenario import generate, paper_default
from signalfree.launch import cli, configuration
from signalfree.launch.analysis.run_metadata import load_run
from signalfree.launch.recording import metadata_values

ENDPOINT = "tcp/127.0.0.1:7447"

# A sampled scenario whose own [params] must shape its traffic: t_δ = 2 s spreads the
# admissions (β(0) >= t_δ), the mass changes f*, a lower v_max the speeds.
SCENARIO = """\
seed = 4
n_vehicles = 8
rate_veh_h_lane = 900
fleet = "mixed"

[params.road]
t_delta_s = 2.0
v_max_mps = 13.0

[params.body]
mass_kg = 1500.0
"""
SCENARIO_PARAMS = """\
[road]
t_delta_s = 2.0
v_max_mps = 13.0

[body]
mass_kg = 1500.0
"""


@pytest.fixture
def scenario_file(tmp_path: Path) -> Path:
    path = tmp_path / "scenario.toml"
    path.write_text(SCENARIO)
    return path


def own_traffic(params: Params):
    """The scenario file's traffic sampled with ``params`` (what every entry point must get)."""
    return generate(8, 900, seed=4, fleet="mixed", road=params.road, body=params.body)


def cli_json(capsys, *argv: str) -> dict:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


def cli_error(capsys, *argv: str) -> str:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    assert code == 2, (out, err)
    assert out == "" and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def parse(*argv: str):
    """(args, command module) as ``signalfree`` parses them."""
    parser, _ = cli.build_parser(argv[0])
    module = __import__(f"signalfree.launch.{cli.COMMANDS[argv[0]].module}", fromlist=["_"])
    return parser.parse_args(list(argv)), module


NODE_ARGV = {
    "coordinator": ("coordinator", "--endpoint", ENDPOINT, "--run-id", "r1"),
    "agent": ("agent", "--endpoint", ENDPOINT, "--run-id", "r1", "--vid", "v01"),
    "recorder": ("recorder", "--endpoint", ENDPOINT, "--run-id", "r1", "--out", "unused.mcap"),
}


# -- the same configuration at every entry point -----------------------------------------------

def test_run_takes_the_scenario_params_for_the_traffic_and_the_mpc(capsys, scenario_file):
    cfg = cli_json(capsys, "run", "--scenario", str(scenario_file), "--print-config")
    params = Params.from_dict(cfg["params"])
    assert params.road.t_delta_s == 2.0 and params.body.mass_kg == 1500.0
    assert cfg["sources"]["params.road.t_delta_s"] == f"scenario file {scenario_file}"
    assert cfg["sources"]["params.road.ds_m"] == "default"
    assert cfg["sources"]["scenario.seed"] == f"scenario file {scenario_file}"
    assert cfg["sources"]["scenario.entry_rule"] == "default"
    # admitted with t_δ = 2.0 (and the file's mass and speed range), not the defaults
    traffic = [v.to_dict() for v in own_traffic(params).vehicles]
    assert cfg["scenario"]["vehicles"] == traffic
    assert traffic != [v.to_dict() for v in own_traffic(Params()).vehicles]
    assert max(v["v0_mps"] for v in traffic) <= 13.0


@pytest.mark.parametrize("node", sorted(NODE_ARGV))
@pytest.mark.parametrize("flags", [(), ("--scenario", "{scenario}"),
                                   ("--params", "{params}", "--seed", "3", "--vehicles", "5",
                                    "--set", "road.t_delta_s=1.5")])
def test_node_commands_resolve_what_run_resolves(capsys, tmp_path, scenario_file, node, flags):
    params_file = tmp_path / "p.toml"
    params_file.write_text(SCENARIO_PARAMS)
    flags = tuple(f.format(scenario=scenario_file, params=params_file) for f in flags)
    run = cli_json(capsys, "run", *flags, "--print-config")
    ours = cli_json(capsys, *NODE_ARGV[node], *flags, "--print-config")
    assert ours == {k: run[k] for k in ("params", "scenario", "network", "faults", "sources")}


def test_node_processes_get_the_scenario_params(tmp_path, scenario_file):
    """What the node processes are started with: the agent's params and spec, the coordinator's
    roster and the recorder's metadata, all from the scenario file's [params]."""
    config = configuration.load(scenario_file=scenario_file)
    assert config.params.road.t_delta_s == 2.0
    assert config.scenario.vehicles == own_traffic(config.params).vehicles

    args, agent = parse(*NODE_ARGV["agent"], "--scenario", str(scenario_file))
    a = agent.agent_config(args, configuration.from_args(args))
    v01 = config.scenario.vehicle("v01")
    assert a.params == config.params.to_dict()
    assert (a.spec.vid, a.spec.vtype, a.spec.admit_s, a.spec.v0_mps) == \
        (v01.vid, v01.vtype, v01.admit_s, v01.v0_mps)

    args, coordinator = parse(*NODE_ARGV["coordinator"], "--scenario", str(scenario_file))
    c = coordinator.coordinator_config(args, configuration.from_args(args))
    assert list(c.roster) == config.scenario.roster()

    args, recorder = parse(*NODE_ARGV["recorder"], "--scenario", str(scenario_file))
    r = recorder.recorder_config(args, configuration.from_args(args))
    scenario, params = load_run({"scenario": r.scenario, "params": r.params})
    assert scenario == config.scenario and params == config.params
    assert metadata_values(r.params)["run_id"] == "r1"


def test_compose_recorder_records_the_default_scenario():
    args, recorder = parse(*NODE_ARGV["recorder"])
    r = recorder.recorder_config(args, configuration.from_args(args))
    assert load_run({"scenario": r.scenario, "params": r.params}) == (paper_default(), Params())


def test_solo_scenario_takes_its_params(capsys, scenario_file):
    run = cli_json(capsys, "run", "--scenario", str(scenario_file), "--print-config")
    solo = cli_json(capsys, "solo", "--scenario", str(scenario_file), "--print-config")
    assert solo == {k: run[k] for k in ("params", "scenario", "network", "faults", "sources")}
    # and the trip is checked against them: v0 = 14 is above the file's v_max = 13
    err = cli_error(capsys, "solo", "--type", "cv", "--v0", "14", "--scenario", str(scenario_file))
    assert "[0.1, 13]" in err


def test_study_resolves_params_as_run_does(capsys, tmp_path, monkeypatch):
    """study's --params (its traffic is the sweep's): the file gives the parameters that run
    gets from it, and each study run samples its traffic with them."""
    from signalfree.launch import inprocess
    from signalfree.launch.study.cli import build_setup
    from signalfree.launch.study.runs import compute_run
    from signalfree.launch.study.tasks import make_task

    params_file = tmp_path / "p.toml"
    params_file.write_text(SCENARIO_PARAMS)
    args, _ = parse("study", "tradeoff", "--params", str(params_file), "--seeds", "4",
                    "--n-cavs", "8", "--rate", "900")
    setup = build_setup(args)
    run = cli_json(capsys, "run", "--params", str(params_file), "--seed", "4", "--vehicles", "8",
                   "--rate", "900", "--fleet", "cv", "--print-config")
    assert setup.base == Params.from_dict(run["params"])

    seen = {}

    class Stop(Exception):
        pass

    def fake_run(scenario, params, **kwargs):
        seen["scenario"], seen["params"] = scenario, params
        raise Stop

    monkeypatch.setattr(inprocess, "run_inprocess", fake_run)
    w1 = setup.base.weights.time_per_s
    with pytest.raises(Stop):
        compute_run(make_task("cv", 4, 8, 900.0, setup.base, w1))
    assert seen["params"] == setup.base
    assert [v.to_dict() for v in seen["scenario"].vehicles] == run["scenario"]["vehicles"]


def test_study_scenario_gives_its_params_to_every_run(capsys, scenario_file):
    """study --scenario: the file's [params] are the base of every run, as run gets them."""
    from signalfree.launch.study.cli import build_setup

    args, _ = parse("study", "tradeoff", "--scenario", str(scenario_file), "--seeds", "4")
    setup = build_setup(args)
    run = cli_json(capsys, "run", "--scenario", str(scenario_file), "--print-config")
    assert setup.base == Params.from_dict(run["params"])
    assert setup.base.road.t_delta_s == 2.0


# -- precedence ------------------------------------------------------------------------------

def test_precedence_cli_over_scenario_over_params_file_over_defaults(capsys, tmp_path):
    params_file = tmp_path / "p.toml"
    params_file.write_text("[road]\nt_delta_s = 1.2\n[body]\nmass_kg = 1300.0\n"
                           "[weights]\nfuel_per_g = 2.0\n")
    scenario_file = tmp_path / "s.toml"
    scenario_file.write_text("seed = 2\nn_vehicles = 10\n"
                             "[params.road]\nt_delta_s = 1.5\n[params.body]\nmass_kg = 1400.0\n")
    cfg = cli_json(capsys, "run", "--params", str(params_file), "--scenario", str(scenario_file),
                   "--set", "road.t_delta_s=1.8", "--print-config")
    p, src = Params.from_dict(cfg["params"]), cfg["sources"]
    assert p.road.t_delta_s == 1.8 and src["params.road.t_delta_s"] == "cli --set"
    assert p.body.mass_kg == 1400.0 and \
        src["params.body.mass_kg"] == f"scenario file {scenario_file}"
    assert p.weights.fuel_per_g == 2.0 and \
        src["params.weights.fuel_per_g"] == f"params file {params_file}"
    assert p.road.v_max_mps == 15.0 and src["params.road.v_max_mps"] == "default"
    # the traffic was admitted with the final values, every level included
    final = generate(10, 700, seed=2, road=p.road, body=p.body)
    assert cfg["scenario"]["vehicles"] == [v.to_dict() for v in final.vehicles]
    without_cli = generate(10, 700, seed=2, road=p.replace(road={"t_delta_s": 1.5}).road,
                           body=p.body)
    assert final.vehicles != without_cli.vehicles
    # the scenario keeps its own [params] as given (recorded as the run's metadata)
    assert cfg["scenario"]["param_overrides"] == {"road": {"t_delta_s": 1.5},
                                                  "body": {"mass_kg": 1400.0}}


def test_traffic_flags_without_a_scenario(capsys):
    cfg = cli_json(capsys, "run", "--vehicles", "6", "--fleet", "bev", "--print-config")
    assert cfg["scenario"]["vehicles"] == \
        [v.to_dict() for v in generate(6, 700, seed=1, fleet="bev").vehicles]
    assert cfg["sources"]["scenario.n_vehicles"] == "cli --vehicles"
    assert cfg["sources"]["scenario.fleet"] == "cli --fleet"
    assert cfg["sources"]["scenario.seed"] == "default"


def test_set_reads_toml_values_and_bare_words():
    c = configuration.load(settings=["solver.braking_bound=paper", "solver.max_iter=50",
                                     "solver.trapezoid_time=false", 'weights.soc_reference="trip"'],
                           traffic=False)
    s = c.params.solver
    assert (s.braking_bound, s.max_iter, s.trapezoid_time) == ("paper", 50, False)
    assert c.scenario is None and c.sources["params.solver.max_iter"] == "cli --set"


def test_explicit_vehicle_list_is_admitted_with_the_final_params(tmp_path):
    path = tmp_path / "x.toml"
    path.write_text('[[vehicle]]\narrival_s = 0.0\nv0_mps = 3.0\ndirection = "N"\nvtype = "cv"\n'
                    '[[vehicle]]\narrival_s = 0.5\nv0_mps = 3.0\ndirection = "N"\nvtype = "cv"\n'
                    "[params.road]\nt_delta_s = 2.0\n")
    c = configuration.load(scenario_file=path)
    assert c.scenario.vehicles[1].admit_s == pytest.approx(2.0 + 0.5)  # β(0) = t_δ, + margin
    c = configuration.load(scenario_file=path, settings=["road.t_delta_s=3.0"])
    assert c.scenario.vehicles[1].admit_s == pytest.approx(3.0 + 0.5)
    assert c.sources["scenario.vehicles"] == f"scenario file {path}"


# -- errors ----------------------------------------------------------------------------------

@pytest.mark.parametrize("command", ["run", "agent", "coordinator", "recorder"])
@pytest.mark.parametrize("flag", [("--vehicles", "4"), ("--seed", "1"), ("--rate", "700"),
                                  ("--fleet", "cv")])
def test_scenario_with_a_traffic_flag_is_an_error_naming_both(capsys, scenario_file, command,
                                                              flag):
    argv = NODE_ARGV.get(command, ("run",))
    err = cli_error(capsys, *argv, "--scenario", str(scenario_file), *flag, "--print-config")
    assert err.startswith("ConfigError: ") and "--scenario" in err and flag[0] in err
    assert str(scenario_file) in err


@pytest.mark.parametrize("command", ["run", "solo", "agent"])
def test_params_directory_or_missing_file_is_one_line(capsys, tmp_path, command):
    argv = NODE_ARGV.get(command, (command,))
    err = cli_error(capsys, *argv, "--params", str(tmp_path), "--print-config")
    assert "cannot read params file" in err and str(tmp_path) in err
    err = cli_error(capsys, *argv, "--params", str(tmp_path / "no.toml"), "--print-config")
    assert "params file not found" in err and "no.toml" in err
    err = cli_error(capsys, *argv, "--scenario", str(tmp_path), "--print-config")
    assert "cannot read scenario file" in err
    err = cli_error(capsys, *argv, "--scenario", str(tmp_path / "no.toml"), "--print-config")
    assert "scenario file not found" in err


@pytest.mark.parametrize("which, text, kind, needles", [
    ("params", "[road\n", ConfigError, ["params file", "not valid TOML"]),
    ("params", "seed = 3\n", UnknownKeyError, ["'seed'", "params of params file"]),
    ("params", "[road]\nspeed_limit = 3\n", UnknownKeyError,
     ["'speed_limit'", "params.road of params file"]),
    ("params", "road = 3\n", ConfigError, ["params.road must be a table", "params file"]),
    ("params", "[road]\nds_m = 'two'\n", ConfigError, ["params file", "road.ds_m must be float"]),
    ("scenario", "[params.road]\nt_delta = 1.0\n", UnknownKeyError,
     ["'t_delta'", "params.road of scenario file"]),
    ("scenario", "[params.road]\nv_min_mps = 16.0\n", ConfigError,
     ["scenario file", "v_min_mps"]),
    ("scenario", "seeed = 1\n", UnknownKeyError, ["'seeed'", "scenario file"]),
])
def test_bad_files_name_the_file(tmp_path, which, text, kind, needles):
    path = tmp_path / f"{which}.toml"
    path.write_text(text)
    with pytest.raises(kind) as err:
        configuration.load(**{f"{which}_file": path})
    message = str(err.value)
    assert str(path) in message and all(n in message for n in needles), message


@pytest.mark.parametrize("setting, kind, needle", [
    ("road.t_delta_s", ConfigError, "GROUP.KEY=VALUE"),
    ("t_delta_s=2", ConfigError, "GROUP.KEY=VALUE"),
    ("road.t_delta_s=", ConfigError, "GROUP.KEY=VALUE"),
    ("road.speed=2", UnknownKeyError, "params.road of --set road.speed=2"),
    ("roads.t_delta_s=2", UnknownKeyError, "'roads'"),
    ("road.ds_m=two", ConfigError, "--set road.ds_m=two: params.road.ds_m must be float"),
    ("road.t_delta_s=-1", ConfigError, "road.t_delta_s must be a positive"),
])
def test_bad_settings(setting, kind, needle):
    with pytest.raises(kind, match=None) as err:
        configuration.load(settings=[setting])
    assert needle in str(err.value)


def test_a_value_is_reported_against_the_level_that_broke_it(tmp_path):
    params_file = tmp_path / "p.toml"
    params_file.write_text("[road]\nv_max_mps = 20.0\n")
    scenario_file = tmp_path / "s.toml"
    scenario_file.write_text("[params.road]\nv_exit_mps = 18.0\n")
    c = configuration.load(params_file=params_file, scenario_file=scenario_file, traffic=False)
    assert (c.params.road.v_max_mps, c.params.road.v_exit_mps) == (20.0, 18.0)
    with pytest.raises(ConfigError, match="--set road.v_max_mps=16: road.v_exit_mps"):
        configuration.load(params_file=params_file, scenario_file=scenario_file,
                           settings=["road.v_max_mps=16"])


@pytest.mark.parametrize("argv, needle", [
    (("--vehicles", "0"), "--vehicles must be an integer in [1, 100000]"),
    (("--rate", "-5"), "--rate must be a positive number"),
    (("--rate", "nan"), "--rate must be a positive number"),
    (("--seed", "-1"), "--seed must be an integer >= 0"),
])
def test_bad_traffic_flags(capsys, argv, needle):
    assert needle in cli_error(capsys, "run", *argv, "--print-config")


# -- the node commands as processes, as docker-compose starts them ------------------------------

@pytest.mark.slow
def test_node_processes_run_the_scenario_with_its_params(tmp_path):
    """recorder, coordinator and two agents, each `signalfree ... --scenario S` in its own
    process: the second CAV enters t_δ = 2 s (the file's, not the default 1 s) plus the margin
    behind the first, and the log records the loader's scenario and parameters."""
    import os
    import signal
    import subprocess
    import sys
    import threading

    from signalfree.common.keys import RunKeys
    from signalfree.common.messages import PlanMessage, decode_message
    from signalfree.common.zenoh_bus import ZenohBus, open_router
    from signalfree.common.zenoh_config import client_config
    from signalfree.launch.analysis.prices import price
    from signalfree.launch.recording import LogReader
    from signalfree.launch.run import summarise_log

    path = tmp_path / "two.toml"
    path.write_text('[[vehicle]]\nvid = "a"\narrival_s = 0.0\nv0_mps = 8.0\ndirection = "N"\n'
                    'vtype = "cv"\n'
                    '[[vehicle]]\nvid = "b"\narrival_s = 0.5\nv0_mps = 8.0\ndirection = "N"\n'
                    'vtype = "cv"\n'
                    "[params.road]\nt_delta_s = 2.0\n")
    expected = configuration.load(scenario_file=path)
    b = expected.scenario.vehicle("b")
    assert b.admit_s >= 2.5 and b.admit_s == pytest.approx(2.0 + 0.5)
    keys = RunKeys("cfgnodes")
    out = tmp_path / "nodes.mcap"
    procs: list[subprocess.Popen] = []

    def start(*argv: str) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, "-m", "signalfree.launch.cli", argv[0], "--endpoint", endpoint,
             "--run-id", keys.run_id, "--scenario", str(path), *argv[1:]],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        procs.append(proc)
        return proc

    with open_router() as router, ZenohBus.open(client_config(router.endpoint)) as bus:
        endpoint = router.endpoint
        ready = threading.Event()
        bus.watch_liveliness(keys.recorder_alive(), lambda k: ready.set(), lambda k: None)
        try:
            recorder = start("recorder", "--out", str(out), "--expected-exits", "2",
                             "--timeout", "300")
            assert ready.wait(120), "the recorder never became ready"
            start("agent", "--vid", "a")
            start("agent", "--vid", "b")
            start("coordinator")
            _, err = recorder.communicate(timeout=300)
            assert recorder.returncode == 0, err
            for proc in procs[1:3]:  # the agents exit after L+S
                proc.communicate(timeout=60)
                assert proc.returncode == 0
        finally:
            for proc in procs:
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGTERM)
                    try:
                        proc.communicate(timeout=20)
                    except subprocess.TimeoutExpired:
                        os.killpg(proc.pid, signal.SIGKILL)
                        proc.communicate()

    with LogReader(out) as log:
        assert load_run(log.metadata()) == (expected.scenario, expected.params)
        first = {}
        for rec in log.messages(keys.plan("b")):
            msg = decode_message(rec.payload)
            if isinstance(msg, PlanMessage) and msg.k == 0:
                first = msg
                break
    assert first and first.t >= b.admit_s - 1e-9  # entered no earlier than the file's rule
    summary = summarise_log(out, price("2022-10"))
    assert summary["safety"]["ok"] and summary["vehicles"] == 2


def test_formulation_paper_is_a_preset_under_the_files_and_set():
    c = configuration.load(formulation="paper", settings=["solver.braking_bound=tyre"],
                           traffic=False)
    s, w = c.params.solver, c.params.weights
    assert (s.time_bounds, s.trapezoid_time, s.power_bounds, w.soc_reference) == \
        ("relaxed", False, "relaxed", "horizon")
    assert s.braking_bound == "tyre"  # --set wins over the preset
    assert c.sources["params.solver.time_bounds"] == "formulation paper"
    assert c.sources["params.solver.braking_bound"] == "cli --set"
    d = configuration.load(traffic=False).params
    assert d == Params() and d.solver.time_bounds == "tangent"  # the default is "corrected"
    with pytest.raises(ConfigError, match="--formulation"):
        configuration.load(formulation="printed", traffic=False)
