"""``signalfree plot``: the figures of a run log (launch/log_plot.py)."""

from __future__ import annotations


import pytest

from signalfree.launch.recording import LogWriter

from conftest import run_cli as run
from conftest import truncated_copy
from signalfree.launch.log_plot import FIGURES, _label_shifts, read_run

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_plot_writes_png_and_svg_of_every_figure(small_log, tmp_path, capsys):
    out = tmp_path / "figs"
    code, stdout, err = run(capsys, "plot", small_log, "-o", out)
    assert code == 0, err
    for name in FIGURES:
        png, svg = out / f"{name}.png", out / f"{name}.svg"
        assert png.read_bytes()[:8] == PNG_MAGIC
        assert "<svg" in svg.read_text(encoding="utf-8")[:2000]
        assert str(png) in stdout and str(svg) in stdout
    # The SVGs keep their text as text: Fig. 2 labels every CAV and the merging zone.
    fig2 = (out / "fig2_distance_time.svg").read_text(encoding="utf-8")
    for vid in read_run(small_log).plans:
        assert f">{vid}<" in fig2
    assert "merging zone" in fig2
    assert err == ""


def test_format_selects_files(small_log, tmp_path, capsys):
    code, _, err = run(capsys, "plot", small_log, "-o", tmp_path, "--format", "svg",
                       "--price", "2021-10")
    assert code == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{n}.svg" for n in FIGURES)


def test_not_mcap_is_exit_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "notes.txt"
    bad.write_text("not a log\n")
    code, out, err = run(capsys, "plot", bad, "-o", tmp_path / "figs")
    assert code == 2
    assert err.startswith("NotALogError:") and err.count("\n") == 1
    assert "Traceback" not in err and out == ""
    assert not (tmp_path / "figs").exists()


@pytest.mark.parametrize("argv, word", [
    (["--format", "png,jpeg"], "--format"),
    (["--price", "1999-01"], "1999-01"),
])
def test_bad_options_are_exit_2(small_log, tmp_path, capsys, argv, word):
    code, _, err = run(capsys, "plot", small_log, "-o", tmp_path, *argv)
    assert code == 2
    assert err.startswith("ConfigError:") and word in err


def test_log_without_plans_is_exit_2(tmp_path, capsys):
    empty = tmp_path / "empty.mcap"
    with LogWriter(empty):
        pass
    code, _, err = run(capsys, "plot", empty, "-o", tmp_path / "figs")
    assert code == 2
    assert err.startswith("LogError:") and "no plan messages" in err


def test_truncated_log_is_plotted_from_its_complete_part(small_log, tmp_path, capsys):
    cut = truncated_copy(small_log, tmp_path / "cut.mcap")
    data = read_run(cut)
    assert data.truncated and data.incomplete  # the cut lost the last CAVs' exits
    code, _, err = run(capsys, "plot", cut, "-o", tmp_path / "figs", "--format", "png")
    assert code == 0, err
    assert "truncated" in err and "no exit message" in err
    assert all((tmp_path / "figs" / f"{n}.png").exists() for n in FIGURES)


def test_read_run_takes_own_plan_keys_only(small_log):
    data = read_run(small_log)
    assert sorted(data.plans) == [f"v0{i}" for i in range(1, 7)]
    for vid, plans in data.plans.items():
        assert [m.k for m in plans] == list(range(81))  # no relayed duplicates
        assert all(m.vid == vid for m in plans)
    assert data.run_id == "inproc" and not data.truncated and data.params_from_log
    assert data.note() == ""


def test_label_shifts_separate_close_labels():
    assert _label_shifts([0.0, 5.0, 10.0], 0.5) == [0.0, 0.0, 0.0]
    assert _label_shifts([1.0, 0.0, 1.1, 0.05], 0.5) == [0.0, 0.0, 7.0, 7.0]
