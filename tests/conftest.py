"""Shared fixtures: small run logs made by the real system (in-process coordinator and agents)."""

from __future__ import annotations

import pytest

from signalfree.common.params import Params
from signalfree.launch.analysis.run_metadata import params_record, scenario_record
from signalfree.common.scenario import generate


def make_log(path, *, n=6, seed=3, fleet="mixed", params=None):
    """Run ``n`` CAVs in one process and record the run to ``path`` (a valid MCAP log)."""
    from signalfree.launch.inprocess import run_inprocess

    params = params or Params()
    scenario = generate(n, 700, seed, fleet, params.road, params.body)
    run_inprocess(scenario, params, record_path=str(path), metadata={
        "scenario": scenario_record(scenario, params), "params": params_record(params)})
    return path


@pytest.fixture(scope="session")
def small_log(tmp_path_factory):
    """A 6-CAV mixed-fleet log (read-only: copy it before changing it)."""
    return make_log(tmp_path_factory.mktemp("logs") / "small.mcap")


@pytest.fixture(autouse=True)
def _restore_root_log_level():
    """The CLI's --log-level configures the root logger; give every test its own."""
    import logging

    root = logging.getLogger()
    level = root.level
    yield
    root.setLevel(level)


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    """Run ``signalfree ARGV...`` in-process: (exit code, stdout, stderr)."""
    from signalfree.launch import cli

    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def truncated_copy(src, dst, keep=0.6, chunk_size=16 * 1024):
    """``src`` rewritten in small chunks, then cut at ``keep`` of its size: a log whose writer
    was killed, with some complete chunks whatever the recorder's wall-time flushes did."""
    from signalfree.launch.recording import LogReader, LogWriter

    with LogReader(src) as r, LogWriter(dst, chunk_size=chunk_size, stamp=False,
                                        clock=lambda: 0.0) as w:
        for name, data in r.metadata_records():
            w.add_metadata(name, data)
        for rec in r.messages():
            w.write(rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns)
    data = dst.read_bytes()
    dst.write_bytes(data[: int(len(data) * keep)])
    return dst
