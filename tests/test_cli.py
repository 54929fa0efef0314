"""The ``signalfree`` entry point: dispatch, exit codes, error printing, and ``solo``.

Everything runs in-process through ``main([...])`` except the import-weight checks, which need
a fresh interpreter. Nothing here opens a socket.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import types

import pytest

from signalfree.common.errors import LogError, MessageError, SignalfreeError, UnknownKeyError
from signalfree.common.params import Params
from signalfree.common.version import __version__
from signalfree.launch import cli
from signalfree.launch.solo import JSON_KEYS

REQUIRED_SOLO_KEYS = {"travel_time_s", "fuel_g", "elec_J", "soc_end", "v_exit", "max_relax_gap",
                      "solve_ms_p50", "solve_ms_p99", "status_counts"}


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


# --- global options and dispatch ---------------------------------------------------------

def test_version(capsys):
    code, out, _ = run(capsys, "--version")
    assert code == 0
    assert out.strip() == f"signalfree {__version__}"


def test_help_lists_every_command(capsys):
    code, out, _ = run(capsys, "--help")
    assert code == 0
    for name in cli.COMMANDS:
        assert name in out


def test_no_command_is_a_usage_error(capsys):
    code, _, err = run(capsys)
    assert code == 2
    assert "COMMAND" in err


def test_unknown_subcommand_exits_2(capsys):
    code, _, err = run(capsys, "no-such-command")
    assert code == 2
    assert "invalid choice" in err


def test_bad_log_level_exits_2(capsys):
    code, _, err = run(capsys, "--log-level", "loud", "solo", "--print-config")
    assert code == 2
    assert "--log-level" in err


def test_unrecognized_argument_exits_2(capsys):
    code, _, err = run(capsys, "solo", "--print-config", "--no-such-flag")
    assert code == 2
    assert "--no-such-flag" in err


def test_missing_command_module_is_not_available(capsys, monkeypatch):
    monkeypatch.setitem(cli.COMMANDS, "study",
                        cli.CommandSpec("no_such_module_for_tests", "parameter studies"))
    code, out, err = run(capsys, "study", "--any", "thing")
    assert code == 3
    assert out == ""
    assert "not available in this build" in err
    assert "signalfree.launch.no_such_module_for_tests" in err


def _fake_command(monkeypatch, name: str, module: types.ModuleType) -> None:
    full = f"{cli.PACKAGE}.{module.__name__}"
    monkeypatch.setitem(sys.modules, full, module)
    monkeypatch.setitem(cli.COMMANDS, name, cli.CommandSpec(module.__name__, "a fake command"))


def test_module_without_the_plug_in_functions_is_not_available(capsys, monkeypatch):
    _fake_command(monkeypatch, "plot", types.ModuleType("fake_no_command"))
    code, _, err = run(capsys, "plot", "run.mcap")
    assert code == 3
    assert "not available in this build" in err
    assert "add_arguments or command" in err


def _module_that(behaviour) -> types.ModuleType:
    m = types.ModuleType("fake_cmd")

    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--flag", action="store_true")

    def command(args: argparse.Namespace) -> int:
        return behaviour(args)

    m.add_arguments, m.command = add_arguments, command
    return m


def _raise(exc: BaseException):
    def behaviour(_args):
        raise exc
    return behaviour


@pytest.mark.parametrize("behaviour, code, first", [
    (lambda a: 0, 0, None),
    (lambda a: 1, 1, None),  # a check found a problem
    (lambda a: 7 if a.flag else 0, 0, None),  # the module's own arguments are parsed
    (_raise(UnknownKeyError("params.road", ["foo"], ["ds_m"])), 2, "UnknownKeyError: "),
    (_raise(LogError("run.mcap: no summary")), 2, "LogError: run.mcap: no summary"),
    (_raise(MessageError("bad payload")), 2, "MessageError: bad payload"),
    (_raise(SignalfreeError("no usable solver")), 3, "SignalfreeError: no usable solver"),
    (_raise(ValueError("boom\nsecond line")), 3, "InternalError: ValueError: boom second line"),
    (_raise(KeyboardInterrupt()), 130, "interrupted"),
])
def test_exit_codes_and_error_lines(capsys, monkeypatch, behaviour, code, first):
    _fake_command(monkeypatch, "export", _module_that(behaviour))
    got, _, err = run(capsys, "export")
    assert got == code
    if first is None:
        assert err == ""
    else:
        lines = err.strip().splitlines()
        assert len(lines) == 1, err  # one line, no traceback at the default log level
        assert lines[0].startswith(first)


def test_traceback_only_with_debug(capsys, monkeypatch):
    _fake_command(monkeypatch, "export", _module_that(_raise(ValueError("boom"))))
    code, _, err = run(capsys, "--log-level", "debug", "export")
    assert code == 3
    assert "Traceback" in err
    assert err.strip().splitlines()[-1] == "InternalError: ValueError: boom"


def test_module_that_fails_to_import_is_a_failure_not_missing(capsys, monkeypatch):
    finder_name = f"{cli.PACKAGE}.fake_broken"

    class Broken:
        def find_spec(self, name, path=None, target=None):
            if name == finder_name:
                raise ModuleNotFoundError("No module named 'some_dependency'",
                                          name="some_dependency")
            return None

    monkeypatch.setattr(sys, "meta_path", [Broken(), *sys.meta_path])
    monkeypatch.setitem(cli.COMMANDS, "replay", cli.CommandSpec("fake_broken", "broken"))
    code, _, err = run(capsys, "replay")
    assert code == 3
    assert err.startswith("InternalError: ModuleNotFoundError")
    assert "some_dependency" in err


def test_only_the_selected_command_module_is_imported():
    # A fresh interpreter: --version and --help import neither cvxpy nor zenoh, and neither
    # does importing any command module that exists (heavy imports belong inside command()).
    code = (
        "import importlib, sys\n"
        "from signalfree.launch import cli\n"
        "assert cli.main(['--version']) == 0\n"
        "assert cli.main(['--help']) == 0\n"
        "for spec in cli.COMMANDS.values():\n"
        "    try:\n"
        "        importlib.import_module(cli.PACKAGE + '.' + spec.module)\n"
        "    except ModuleNotFoundError as e:\n"
        "        if e.name != cli.PACKAGE + '.' + spec.module: raise\n"
        "heavy = sorted(m for m in ('cvxpy', 'zenoh', 'clarabel', 'matplotlib') "
        "if m in sys.modules)\n"
        "print('HEAVY', heavy)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "HEAVY []" in proc.stdout, proc.stdout


def test_router_adapter_matches_router_parser():
    from signalfree.launch import cmd_router, router

    def options(parser: argparse.ArgumentParser) -> dict[str, object]:
        return {opt: a.default for a in parser._actions for opt in a.option_strings
                if opt not in ("-h", "--help")}

    ours = argparse.ArgumentParser()
    cmd_router.add_arguments(ours)
    assert options(ours) == options(router.build_parser())


# --- solo ----------------------------------------------------------------------------------

def test_solo_json(capsys):
    code, out, err = run(capsys, "solo", "--type", "shev", "--v0", "5", "--json")
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1  # exactly one JSON object
    data = json.loads(lines[0])
    assert isinstance(data, dict)
    assert REQUIRED_SOLO_KEYS <= set(data)
    assert set(JSON_KEYS) <= set(data)
    assert data["vtype"] == "shev" and data["v0"] == 5.0
    assert data["price_period"] == "2022-10"
    assert data["v_exit"] == pytest.approx(10.0, abs=1e-3)
    assert data["travel_time_s"] > 0 and data["fuel_g"] > 0
    assert 0 < data["soc_end"] < 1 and data["soc_start"] == 0.6
    assert data["solve_ms_p99"] >= data["solve_ms_p50"] > 0
    assert sum(data["status_counts"].values()) == data["steps"] == 80
    assert math.isfinite(data["cost_pence"]) and data["cost_pence"] > 0


def test_solo_summary_is_human_readable(capsys):
    code, out, err = run(capsys, "solo", "--type", "cv", "--v0", "8", "--price", "2021-10")
    assert code == 0, err
    for text in ("travel time", "fuel", "electric energy", "SOC", "trip cost", "Oct 2021",
                 "relax gap", "p50 / p99", "statuses"):
        assert text in out
    with pytest.raises(json.JSONDecodeError):
        json.loads(out)


@pytest.mark.parametrize("v0", ["99", "0", "-1", "nan"])
def test_solo_v0_out_of_range_exits_2(capsys, v0):
    code, out, err = run(capsys, "solo", "--type", "shev", "--v0", v0)
    assert code == 2
    assert out == ""
    assert err.startswith("ConfigError: --v0")
    assert "[0.1, 15]" in err


def test_solo_needs_type_and_v0(capsys):
    code, _, err = run(capsys, "solo", "--v0", "5")
    assert code == 2
    assert "--type" in err


def test_solo_unknown_period_exits_2(capsys):
    code, _, err = run(capsys, "solo", "--type", "bev", "--v0", "5", "--price", "1999-01")
    assert code == 2
    assert "1999-01" in err and "2022-10" in err


def test_solo_params_unknown_key_exits_2_naming_it(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[road]\nt_delta_s = 1.2\nno_such_key = 3\n")
    code, out, err = run(capsys, "solo", "--type", "shev", "--v0", "5", "--params", str(bad))
    assert code == 2
    assert out == ""
    assert err.startswith("UnknownKeyError: ")
    assert "'no_such_key'" in err and "params.road" in err and str(bad) in err


@pytest.mark.parametrize("text, expect", [
    ("[road\n", "not valid TOML"),
    ("[road]\nds_m = 'two'\n", "road.ds_m must be float"),
])
def test_solo_params_bad_file_exits_2(capsys, tmp_path, text, expect):
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    code, _, err = run(capsys, "solo", "--type", "shev", "--v0", "5", "--params", str(bad))
    assert code == 2
    assert expect in err


def test_solo_params_missing_file_exits_2(capsys, tmp_path):
    code, _, err = run(capsys, "solo", "--print-config", "--params", str(tmp_path / "no.toml"))
    assert code == 2
    assert "params file not found" in err and "no.toml" in err


def test_solo_print_config(capsys, tmp_path):
    code, out, _ = run(capsys, "solo", "--print-config")
    assert code == 0
    data = json.loads(out)
    assert data["params"] == Params().to_dict() and data["scenario"] is None
    assert set(data["sources"].values()) == {"default"}

    mine = tmp_path / "mine.toml"
    mine.write_text("[road]\nt_delta_s = 1.5\n[solver]\nmax_iter = 50\n")
    code, out, _ = run(capsys, "solo", "--print-config", "--params", str(mine))
    assert code == 0
    data = json.loads(out)
    assert data["params"]["road"]["t_delta_s"] == 1.5 and data["params"]["solver"]["max_iter"] == 50
    assert data["sources"]["params.road.t_delta_s"] == f"params file {mine}"


def test_solo_params_apply_to_the_v0_range(capsys, tmp_path):
    mine = tmp_path / "slow.toml"
    mine.write_text("[road]\nv_max_mps = 12.0\n")
    code, _, err = run(capsys, "solo", "--type", "cv", "--v0", "13", "--params", str(mine))
    assert code == 2
    assert "[0.1, 12]" in err
