"""UK petrol and electricity prices used to turn a trip's consumption into pence.

The series ships as ``launch/analysis/data/prices.csv`` (package data of ``signalfree.launch.analysis``), one row
per period with its provenance in the ``source`` column and its ``kind``:

- ``paper``: printed in Tang et al. (IFAC 2023): Oct 2021 and Oct 2022;
- ``derived``: computed from the paper's own statements: 2021 Q4, from "+14 % petrol and
  +52 % electricity to Oct 2022";
- ``approximation``: not from the paper; press figures of the period, as the row's source says
  (often a different series from the paper's). A cell with no defensible figure is empty and
  loads as ``None``; nothing is invented.

Use::

    from signalfree.launch.analysis.prices import OCT_2021, OCT_2022, load_prices, price
    for p in load_prices():                  # the packaged series, in file order
        print(p.period, p.petrol_p_per_l, p.electricity_gbp_per_mwh, p.kind)
    oct22 = price(OCT_2022)                  # one PricePoint
    mine = load_prices("my_prices.csv")      # another series, same columns

A malformed file (missing column, non-numeric or non-positive value, unknown kind, empty source,
duplicate period, a ``paper``/``derived`` row with an empty price) raises
:class:`~signalfree.common.errors.ConfigError` naming the file and the line.
"""

from __future__ import annotations

import csv
import functools
import io
import math
from dataclasses import dataclass
from importlib import resources
from os import PathLike
from pathlib import Path
from typing import Iterable

from signalfree.common.errors import ConfigError

OCT_2021 = "2021-10"  # paper: 226.59 GBP/MWh, 138.64 p/L
OCT_2022 = "2022-10"  # paper: 372.27 GBP/MWh, 163.62 p/L
Q4_2021 = "2021-Q4"  # derived from the paper's +14 % / +52 %
PAPER_PERIODS = (OCT_2021, OCT_2022)

KINDS = ("paper", "derived", "approximation")
COLUMNS = ("period", "label", "petrol_p_per_l", "electricity_gbp_per_mwh", "kind", "source")

_PACKAGE = "signalfree.launch.analysis"
_RESOURCE = "data/prices.csv"


@dataclass(frozen=True)
class PricePoint:
    """The prices of one period, with where they come from.

    A price is ``None`` where the series has no defensible figure for that period; pricing a
    vehicle that needs it raises :class:`ConfigError` (see :mod:`signalfree.launch.analysis.cost`).
    """

    period: str  # "2021-10", "2021-Q4", ...
    label: str  # human text, "Oct 2021"
    petrol_p_per_l: float | None  # retail petrol [pence per litre]
    electricity_gbp_per_mwh: float | None  # electricity [GBP per MWh]
    kind: str  # "paper" | "derived" | "approximation"
    source: str  # provenance: what was printed, derived, averaged or assumed

    @property
    def is_paper(self) -> bool:
        return self.kind == "paper"

    @property
    def petrol_to_electricity(self) -> float | None:
        """Petrol price over electricity price [(p/L) / (GBP/MWh)], None if either is missing.

        A fuel-to-electric cost ratio of fixed trips scales with this number between periods.
        """
        if self.petrol_p_per_l is None or self.electricity_gbp_per_mwh is None:
            return None
        return self.petrol_p_per_l / self.electricity_gbp_per_mwh


def _where(name: str, line: int) -> str:
    return f"{name}, line {line}"


def _number(text: str, column: str, where: str) -> float | None:
    text = text.strip()
    if text == "":
        return None
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f"{where}: {column} must be a number or empty, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{where}: {column} must be a positive finite number, got {text!r}")
    return value


def parse_prices(text: str, name: str = "<prices>") -> list[PricePoint]:
    """Parse CSV text with the columns of :data:`COLUMNS` (extra columns are ignored)."""
    reader = csv.DictReader(io.StringIO(text))
    header = reader.fieldnames
    if header is None:
        raise ConfigError(f"{name}: empty file, expected the header {','.join(COLUMNS)}")
    header = [h.strip() for h in header]
    reader.fieldnames = header
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ConfigError(f"{name}, line 1: missing column(s) {', '.join(missing)}; "
                          f"expected {','.join(COLUMNS)}")
    points: list[PricePoint] = []
    seen: dict[str, int] = {}
    for row in reader:
        where = _where(name, reader.line_num)
        if None in row or any(row.get(c) is None for c in COLUMNS):
            raise ConfigError(f"{where}: expected {len(header)} fields")
        period = row["period"].strip()
        if not period:
            raise ConfigError(f"{where}: empty period")
        if period in seen:
            raise ConfigError(f"{where}: period {period!r} repeats line {seen[period]}")
        seen[period] = reader.line_num
        kind = row["kind"].strip()
        if kind not in KINDS:
            raise ConfigError(f"{where}: unknown kind {kind!r}; known kinds: {', '.join(KINDS)}")
        source = row["source"].strip()
        if not source:
            raise ConfigError(f"{where}: empty source; every price needs its provenance")
        petrol = _number(row["petrol_p_per_l"], "petrol_p_per_l", where)
        elec = _number(row["electricity_gbp_per_mwh"], "electricity_gbp_per_mwh", where)
        if kind in ("paper", "derived") and (petrol is None or elec is None):
            raise ConfigError(f"{where}: a {kind!r} row needs both prices")
        points.append(PricePoint(period=period, label=row["label"].strip() or period,
                                 petrol_p_per_l=petrol, electricity_gbp_per_mwh=elec,
                                 kind=kind, source=source))
    return points


def load_prices(path: str | PathLike[str] | None = None) -> list[PricePoint]:
    """The price series in file order: ``path``, or the packaged ``data/prices.csv``."""
    if path is None:
        return list(_packaged())
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{p}: cannot read the price file ({e.strerror or e})") from None
    return parse_prices(text, str(p))


@functools.lru_cache(maxsize=1)
def _packaged() -> tuple[PricePoint, ...]:
    res = resources.files(_PACKAGE).joinpath(_RESOURCE)
    try:
        text = res.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"packaged {_PACKAGE}/{_RESOURCE} cannot be read ({e}); "
                          "is the package data installed?") from None
    return tuple(parse_prices(text, f"{_PACKAGE}/{_RESOURCE}"))


def price(period: str, prices: Iterable[PricePoint] | None = None) -> PricePoint:
    """The point of ``period`` in ``prices`` (default: the packaged series)."""
    pts = _packaged() if prices is None else tuple(prices)
    for p in pts:
        if p.period == period:
            return p
    raise ConfigError(f"no price for period {period!r}; known: {', '.join(p.period for p in pts)}")
