"""The study design: fleets, W1 grids, seeds, sizes, target times, and :class:`Setup`.

The constants are the documented study (``docs/study.md``) and its ``--quick`` smoke test;
a :class:`Setup` is what one invocation runs with, built from the command line by
``cli.build_setup`` and passed to every other module of the package.

Use::

    setup = Setup(base=Params(), seeds=SEEDS, n=N_CAVS, rate=RATE_VEH_H_LANE, grids=GRIDS,
                  prices=tuple(load_prices(None)), panels=PANELS,
                  prices_path="the packaged series", quick=False)
    setup.tasks("bev", 4.0)      # the RunTask of every seed at W1 = 4
    setup.period("2022-10")      # a PricePoint of the setup's price series
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

from signalfree.launch.analysis.cost import CostModel
from signalfree.common.params import Params
from signalfree.launch.analysis.prices import OCT_2021, OCT_2022, PricePoint, price
from signalfree.launch.study.tasks import RunTask, make_task

FLEETS = ("cv", "shev", "bev")
FLEET_LABELS = {"cv": "CV", "shev": "sHEV", "bev": "BEV"}

# W1 grids [per s]. Chosen from single-seed checks (20 CAVs, seed 2; docs/study.md): the CV
# reaches 14.4 s at W1 = 2 (16.3 s at 1, 18.4 s and an unsafe run at 0.5), the BEV 14.7 s at
# 0.3; all three reach 11.7 s (the traction limit in traffic) at 32. The sHEV barely slows down
# at any W1 (11.9 s at 0.3) because its battery energy is nearly free in its objective.
GRIDS: dict[str, tuple[float, ...]] = {
    "cv": (2.0, 3.0, 4.0, 6.0, 8.0, 16.0, 32.0),
    "shev": (0.3, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0),
    "bev": (0.3, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0),
}
QUICK_GRIDS: dict[str, tuple[float, ...]] = {"cv": (2.0, 32.0), "shev": (0.5, 32.0),
                                             "bev": (0.5, 32.0)}
SEEDS = tuple(range(1, 11))
QUICK_SEEDS = (1,)
N_CAVS = 20
QUICK_N_CAVS = 4
RATE_VEH_H_LANE = 700.0
TARGET_TIME_S = 12.0  # Fig. 4: "an average time cost of approximately 12 s"
CLAIM_TIME_S = 11.5  # Fig. 3 text: "with the average travel time at 11.5 s"
PANELS = (OCT_2021, OCT_2022)


@dataclass(frozen=True)
class Setup:
    """What a study is run with."""

    base: Params
    seeds: tuple[int, ...]
    n: int
    rate: float
    grids: Mapping[str, tuple[float, ...]]
    prices: tuple[PricePoint, ...]
    panels: tuple[str, ...]
    prices_path: str  # "packaged" or the CSV given
    quick: bool

    @property
    def cost_model(self) -> CostModel:
        return CostModel(shev_marginal_fuel_g_per_kj=self.base.shev.fuel_g_per_kj)

    def tasks(self, fleet: str, w1: float) -> list[RunTask]:
        return [make_task(fleet, s, self.n, self.rate, self.base, w1) for s in self.seeds]

    def period(self, name: str) -> PricePoint:
        return price(name, self.prices)

    def has_period(self, name: str) -> bool:
        return any(p.period == name for p in self.prices)
