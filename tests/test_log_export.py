"""``signalfree export``: one row per vehicle per step, values as logged."""

from __future__ import annotations

import csv
import io
import sys

import pytest

from signalfree.common.params import Params
from signalfree.launch.recording import LogReader, LogWriter

from conftest import run_cli as run
from conftest import truncated_copy
from signalfree.launch.log_export import COLUMNS

VIDS = ["v01", "v02", "v03", "v04", "v05", "v06"]


def logged_plans(path):
    """Plans straight from the reader, independent of launch/logs.py."""
    out = {}
    with LogReader(path) as r:
        for rec, msg in r.decoded("sf/*/cav/*/plan"):
            out[(msg.vid, msg.k)] = msg
    return out


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_export_csv_rows_columns_and_values(capsys, small_log, tmp_path):
    out_csv = tmp_path / "run.csv"
    code, out, err = run(capsys, "export", small_log, "--csv", out_csv)
    assert code == 0, err
    assert "wrote 486 rows" in out
    rows = read_csv(out_csv)
    assert tuple(rows[0]) == COLUMNS
    for vid in VIDS:
        mine = [r for r in rows if r["vid"] == vid]
        assert len(mine) == 81
        assert [int(r["k"]) for r in mine] == list(range(81))
    assert [r["vid"] for r in rows[::81]] == VIDS  # crossing order
    plans = logged_plans(small_log)
    assert len(plans) == len(rows)
    mass, ds = Params().body.mass_kg, Params().road.ds_m
    for r in rows:
        m = plans[(r["vid"], int(r["k"]))]
        assert (r["vtype"], r["direction"], int(r["order"]), r["status"], int(r["pid"])) == (
            m.vtype, m.direction, m.order, m.status, m.pid)
        for col, value in (("t_s", m.t), ("v_mps", m.v), ("fuel_g", m.fuel_g),
                           ("elec_J", m.elec_J), ("solve_ms", m.solve_ms),
                           ("relax_gap", m.relax_gap), ("slack_s", m.slack_s)):
            assert float(r[col]) == value, col  # every digit kept
        assert float(r["s_m"]) == m.k * ds
        assert float(r["E_J"]) == pytest.approx(0.5 * mass * m.v**2, rel=1e-12)
        assert (r["soc"] == "") == (m.soc is None)
        if m.soc is not None:
            assert float(r["soc"]) == m.soc
        if m.status == "exit":
            assert r["pred_t_end_s"] == "" and m.k == 80
        else:
            assert float(r["pred_t_end_s"]) == m.pred_t[-1]


def test_export_to_stdout_and_one_vehicle(capsys, small_log):
    code, out, err = run(capsys, "export", small_log, "--csv", "-", "--vehicle", "v04")
    assert code == 0, err
    rows = list(csv.DictReader(io.StringIO(out)))
    assert len(rows) == 81 and {r["vid"] for r in rows} == {"v04"}
    assert rows[0]["vtype"] == "shev" and rows[0]["soc"] != ""


def test_export_unknown_vehicle_exits_2(capsys, small_log, tmp_path):
    code, _, err = run(capsys, "export", small_log, "--csv", tmp_path / "x.csv",
                       "--vehicle", "v99")
    assert code == 2
    assert err.startswith("ConfigError: ") and "v99" in err
    assert not (tmp_path / "x.csv").exists()


def test_export_needs_an_output(capsys, small_log):
    code, _, err = run(capsys, "export", small_log)
    assert code == 2 and err.startswith("ConfigError: ")


def test_export_text_file_exits_2(capsys, tmp_path):
    text = tmp_path / "a.txt"
    text.write_text("hello")
    code, _, err = run(capsys, "export", text, "--csv", tmp_path / "x.csv")
    assert code == 2 and err.startswith("NotALogError: ") and len(err.splitlines()) == 1


def test_export_truncated_log_says_so(capsys, small_log, tmp_path):
    cut = truncated_copy(small_log, tmp_path / "cut.mcap")
    out_csv = tmp_path / "cut.csv"
    code, _, err = run(capsys, "export", cut, "--csv", out_csv)
    assert code == 0, err
    assert "truncated" in err
    assert len(read_csv(out_csv)) == len(logged_plans(cut))


def test_export_skips_undecodable_plans(capsys, small_log, tmp_path):
    path = tmp_path / "junk.mcap"
    with LogReader(small_log) as r, LogWriter(path, clock=lambda: 0.0) as w:
        for rec in r.messages("sf/*/cav/v01/plan"):
            w.write(rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns)
        w.write(rec.topic, b"junk", rec.publish_time_ns, rec.log_time_ns)
    code, out, err = run(capsys, "export", path, "--csv", "-")
    assert code == 0
    assert len(list(csv.DictReader(io.StringIO(out)))) == 81
    assert "skipped 1 plan message" in err


def test_export_parquet(capsys, small_log, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    path = tmp_path / "run.parquet"
    code, _, err = run(capsys, "export", small_log, "--parquet", path)
    assert code == 0, err
    table = pq.read_table(path)
    assert tuple(table.column_names) == COLUMNS
    assert table.num_rows == 486
    assert str(table.schema.field("k").type) == "int64"
    soc = table.column("soc").to_pylist()
    vtypes = table.column("vtype").to_pylist()
    assert all((s is None) == (v == "cv") for s, v in zip(soc, vtypes))


def test_export_parquet_without_pyarrow_exits_2(capsys, small_log, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow now raises ImportError
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    code, out, err = run(capsys, "export", small_log, "--parquet", tmp_path / "x.parquet",
                         "--csv", tmp_path / "x.csv")
    assert code == 2
    assert err.startswith("ConfigError: ") and "pyarrow" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x.parquet").exists() and not (tmp_path / "x.csv").exists()


def test_export_reads_back_with_pandas(capsys, small_log, tmp_path):
    pd = pytest.importorskip("pandas")
    path = tmp_path / "run.csv"
    assert run(capsys, "export", small_log, "--csv", path)[0] == 0
    df = pd.read_csv(path)
    assert list(df.columns) == list(COLUMNS) and len(df) == 486
    assert df.groupby("vid").size().tolist() == [81] * 6
