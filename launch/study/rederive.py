"""Re-derive a written report's claims table from its ``study.json``, with the report's code.

``signalfree study report`` writes ``study.json`` (every trade-off curve, the 12 s runs, the
statistics, the Setup's parameters and price series) and ``report.md``, whose claims table
``claims.claim_rows`` and ``report.claims_table`` make from the first. :func:`differences`
runs those same two functions again on the stored ``study.json`` and compares the table they
give with the one in ``report.md``, cell by cell and number by number: a number edited by hand
in either file, or a report written by other code than the commit's, is a difference.
Nothing is run (no MPC), so it takes well under a second.

Use::

    differences(Path("docs/study-report"))      # [] when every number is re-derived
    setup_of(json.loads(Path(".../study.json").read_text()))   # the Setup the study ran with
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Mapping

from signalfree.common.errors import ConfigError
from signalfree.common.params import Params
from signalfree.launch.analysis.prices import PricePoint
from signalfree.launch.study.claims import claim_rows
from signalfree.launch.study.design import Setup
from signalfree.launch.study.report import CLAIMS_HEADER, claims_table

NUMBER = re.compile(r"[-+−]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def setup_of(results: Mapping[str, Any]) -> Setup:
    """The :class:`~.design.Setup` a ``study.json`` was made with (its ``setup`` section)."""
    s = results["setup"]
    missing = [k for k in ("params", "price_series") if k not in s]
    if missing:
        raise ConfigError(f"study.json: the setup lacks {', '.join(missing)} (written by an "
                          "older version; regenerate the report)")
    return Setup(base=Params.from_dict(s["params"]), seeds=tuple(s["seeds"]), n=s["n"],
                 rate=s["rate"], grids={f: tuple(g) for f, g in s["grids"].items()},
                 prices=tuple(PricePoint(**p) for p in s["price_series"]),
                 panels=tuple(s["panels"]), prices_path=s["prices"], quick=s["quick"])


def rederived_table(results: Mapping[str, Any]) -> list[str]:
    """The claims table (header and rule included) the report's code makes from ``results``."""
    return claims_table(claim_rows(setup_of(results), results["tradeoff"], results["prices"],
                                   results["stats"]))


def table_in(report_text: str) -> list[str]:
    """The claims table of a ``report.md`` (header and rule included), as written."""
    if CLAIMS_HEADER not in report_text:
        raise ConfigError("report.md has no claims table")
    start = report_text.index(CLAIMS_HEADER)
    return report_text[start:].split("\n\n")[0].splitlines()


def _cells(line: str) -> list[str]:
    # the columns are split on unescaped bars ("\\|" is a bar inside a cell)
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def differences(report_dir: Path) -> list[str]:
    """Every difference between the claims table of ``report_dir/report.md`` and the one the
    report's code re-derives from ``report_dir/study.json``: [] when they agree."""
    results = json.loads((report_dir / "study.json").read_text(encoding="utf-8"))
    again = rederived_table(results)
    written = table_in((report_dir / "report.md").read_text(encoding="utf-8"))
    out: list[str] = []
    if len(again) != len(written):
        out.append(f"{len(written) - 2} claim rows in report.md, {len(again) - 2} re-derived")
    for i, (a, w) in enumerate(zip(again, written)):
        ca, cw = _cells(a), _cells(w)
        if len(ca) != len(cw):
            out.append(f"row {i - 1}: {len(cw)} cells in report.md, {len(ca)} re-derived")
            continue
        for col, (x, y) in enumerate(zip(ca, cw)):
            nx, ny = NUMBER.findall(x), NUMBER.findall(y)
            if nx != ny:
                out.append(f"row {i - 1}, column {col + 1}: numbers {ny} in report.md, "
                           f"{nx} re-derived from study.json")
            elif x != y:
                out.append(f"row {i - 1}, column {col + 1}: {y!r} in report.md, {x!r} "
                           "re-derived")
    return out
