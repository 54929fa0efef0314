"""``signalfree recover``: a truncated log rewritten as a file the plain mcap reader accepts."""

from __future__ import annotations

import json

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from signalfree.launch.recording import LogReader

from conftest import run_cli as run
from conftest import truncated_copy


@pytest.fixture
def cut_log(small_log, tmp_path):
    """The first 60 % of a small-chunked copy of ``small_log``: some complete chunks survive."""
    return truncated_copy(small_log, tmp_path / "cut.mcap")


def plain_read(path) -> int:
    """Messages the plain mcap reader reads (it raises on a truncated file)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        n = sum(1 for _ in reader.iter_messages())
        assert reader.get_summary().statistics.message_count == n
    return n


def test_plain_reader_rejects_the_cut_log(cut_log):
    with pytest.raises(McapError):
        plain_read(cut_log)


def test_recover_a_truncated_log(capsys, cut_log, tmp_path):
    with LogReader(cut_log) as r:
        assert r.truncated
        survived = r.message_count()
        stats = r.read_stats()
    assert survived > 0
    fixed = tmp_path / "fixed.mcap"
    code, out, err = run(capsys, "recover", cut_log, "-o", fixed)
    assert code == 0, err
    assert "was truncated" in out and f"kept {survived} message(s)" in out
    assert f"read {stats['bytes_read']} of {stats['bytes_total']} bytes" in out
    assert f"{stats['chunks']} complete chunk(s)" in out
    assert plain_read(fixed) == survived

    code, out, _ = run(capsys, "info", fixed, "--json")
    assert code == 0
    d = json.loads(out)
    assert d["truncated"] is False and d["messages"] == survived
    assert d["recovered"]["truncated"] == "true"
    assert d["scenario"] is not None  # the metadata survived
    code, out, _ = run(capsys, "info", fixed)
    assert "Truncated:     no" in out


def test_recover_a_valid_log_says_it_was_not_truncated(capsys, small_log, tmp_path):
    fixed = tmp_path / "copy.mcap"
    code, out, _ = run(capsys, "recover", small_log, "-o", fixed)
    assert code == 0
    assert "was not truncated" in out
    with LogReader(small_log) as a, LogReader(fixed) as b:
        assert [(m.topic, m.payload, m.log_time_ns) for m in a.messages()] == [
            (m.topic, m.payload, m.log_time_ns) for m in b.messages()]
        assert b.metadata()["scenario"] == a.metadata()["scenario"]


def test_recover_keeps_an_existing_output_without_overwrite(capsys, cut_log, tmp_path):
    fixed = tmp_path / "fixed.mcap"
    fixed.write_bytes(b"keep me")
    code, _, err = run(capsys, "recover", cut_log, "-o", fixed)
    assert code == 2 and err.startswith("ConfigError: ") and "--overwrite" in err
    assert fixed.read_bytes() == b"keep me"
    assert run(capsys, "recover", cut_log, "-o", fixed, "--overwrite")[0] == 0
    plain_read(fixed)


def test_recover_in_place(capsys, cut_log):
    code, _, _ = run(capsys, "recover", cut_log, "-o", cut_log, "--overwrite")
    assert code == 0
    plain_read(cut_log)


def test_recover_bad_input_exits_2(capsys, tmp_path):
    text = tmp_path / "a.txt"
    text.write_text("hello")
    code, _, err = run(capsys, "recover", text, "-o", tmp_path / "out.mcap")
    assert code == 2 and err.startswith("NotALogError: ") and len(err.splitlines()) == 1
    assert not (tmp_path / "out.mcap").exists()
    assert list(tmp_path.iterdir()) == [text]  # no temporary file left behind
    code, _, err = run(capsys, "recover", tmp_path / "none.mcap", "-o", tmp_path / "o.mcap")
    assert code == 2 and err.startswith("ConfigError: ")
    code, _, err = run(capsys, "recover", text, "-o", tmp_path / "no" / "dir.mcap")
    assert code == 2
    code, _, err = run(capsys, "recover", text)  # -o is required
    assert code == 2
