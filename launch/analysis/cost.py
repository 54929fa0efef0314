"""What a trip costs in pence, from its fuel and battery consumption and a period's prices.

Use::

    from signalfree.launch.analysis.cost import CostModel, trip_cost, fleet_mean_cost, mean_cost_gap
    from signalfree.launch.analysis.prices import OCT_2022, price

    model = CostModel()                                    # documented defaults (docs/costs.md)
    c = trip_cost("shev", fuel_g=8.2, elec_J=0.0, soc_start=0.60, soc_end=0.59,
                  price=price(OCT_2022), model=model)
    c.pence_total, c.pence_total_soc_corrected
    fleet = fleet_mean_cost(costs)                         # {"cv": FleetCost, "shev": ..., ...}
    mean_cost_gap(fleet, "shev", "bev")                    # 0.30 means the sHEV costs 30 % more

The cost model (every quantity in the unit its name says):

- **Fuel** (CV, sHEV): ``litres = fuel_g / (1000 g/kg · petrol_density_kg_per_l)``,
  ``pence_fuel = litres · petrol_p_per_l``.
- **Electricity** (BEV): ``elec_J`` is the energy drawn at the battery terminals over the trip
  (negative when regeneration returned more than traction took). The grid supplies it through
  the charger: ``grid_J = elec_J / charging_efficiency``; ``pence_elec = grid_J / 3.6e9 J/MWh ·
  electricity_gbp_per_mwh · 100 p/GBP``. Negative ``elec_J`` gives a negative cost (the grid
  energy a later charge no longer needs), reported as such with ``negative = True``, not clipped.
- **sHEV state of charge** (``shev_soc_value = "fuel"``): the sHEV pays only fuel, but a trip
  that ends with less charge than it began has borrowed energy the engine must later put
  back. ``ΔSOC = soc_end − soc_start``; the stored-energy deficit is
  ``deficit_J = −ΔSOC · energy_per_soc_J`` (``V_oc · Q_max`` of the pack by default); the PS
  must deliver ``deficit_J / shev_charge_path_efficiency`` to restore it, at the marginal rate
  ``α_PS`` (the idle term is excluded: the engine runs anyway), so
  ``fuel_correction_g = shev_marginal_fuel_g_per_kj / 1000 · deficit_J /
  shev_charge_path_efficiency`` and ``pence_soc_correction`` is that fuel priced as above. SOC
  fell → positive (adds cost); SOC rose → negative (a credit at the same rate). The plain fuel
  cost and the corrected one are both reported. With ``"none"`` the correction is 0.

A cost is linear in each price, so between two periods the sHEV/BEV cost ratio of the same
trips scales by ``(petrol_b / elec_b) / (petrol_a / elec_a)``: :func:`shev_bev_ratio_factor`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from signalfree.common.errors import ConfigError
from signalfree.common.params import ShevParams, from_mapping
from signalfree.common.vocabulary import VEHICLE_TYPES
from signalfree.launch.analysis.prices import PricePoint

J_PER_MWH = 3.6e9
PENCE_PER_GBP = 100.0
G_PER_KG = 1000.0
SOC_VALUES = ("fuel", "none")


def shev_energy_per_soc_j(shev: ShevParams | None = None) -> float:
    """Energy stored per unit SOC in the sHEV pack, ``V_oc · Q_max`` [J per unit SOC].

    5.388 MJ with the default pack (300 V · 17 960 A·s). The linear SOC fit of the paper implies
    ``1 / |a_SOC|`` ≈ 5.14 MJ at the terminals instead; pass that as
    ``shev_battery_energy_per_soc_j`` (and a path efficiency of 1) to value SOC on the fit.
    """
    s = shev or ShevParams()
    return s.battery_voc_v * s.battery_capacity_as


@dataclass(frozen=True)
class CostModel:
    """How consumption becomes pence; every choice documented in ``docs/costs.md``."""

    # [chosen] EN 228 petrol at 15 °C is 0.720–0.775 kg/L; 0.745 is the usual mid value
    petrol_density_kg_per_l: float = 0.745
    # [chosen] grid meter → BEV battery terminals: AC charger and charge losses (≈ 0.85–0.92
    # measured for home/Level-2 AC charging)
    charging_efficiency: float = 0.90
    shev_soc_value: str = "fuel"  # "fuel": value ΔSOC at the fuel that restores it; "none"
    # α_PS of the paper (ShevParams.fuel_g_per_kj): marginal fuel per kJ of PS output
    shev_marginal_fuel_g_per_kj: float = 0.059
    # [chosen] PS output → stored charge. In the paper's model the PS output joins the DC bus
    # without loss (F_t = F_PS + F_SS, eq. 18), so the loss is the pack's I²R: V_oc/(V_oc + I R_b)
    # = 0.979 at 10 kW and 0.969 at the 15 kW charging limit of the default pack.
    shev_charge_path_efficiency: float = 0.97

    def __post_init__(self) -> None:
        for name in ("petrol_density_kg_per_l", "charging_efficiency",
                     "shev_marginal_fuel_g_per_kj", "shev_charge_path_efficiency"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool)
                    and math.isfinite(v) and v > 0):
                raise ConfigError(f"cost.{name} must be a positive finite number, got {v!r}")
        for name in ("charging_efficiency", "shev_charge_path_efficiency"):
            if getattr(self, name) > 1:
                raise ConfigError(f"cost.{name} must lie in (0, 1], got {getattr(self, name)}")
        if self.shev_soc_value not in SOC_VALUES:
            raise ConfigError(f"cost.shev_soc_value must be one of {', '.join(SOC_VALUES)}, "
                              f"got {self.shev_soc_value!r}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> "CostModel":
        """Overrides of the defaults; unknown keys raise UnknownKeyError."""
        return from_mapping(cls, data or {}, "cost")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def fuel_pence(self, fuel_g: float, petrol_p_per_l: float) -> float:
        """Pence for ``fuel_g`` grams of petrol at ``petrol_p_per_l`` p/L."""
        return fuel_g / (G_PER_KG * self.petrol_density_kg_per_l) * petrol_p_per_l

    def elec_pence(self, battery_j: float, electricity_gbp_per_mwh: float) -> float:
        """Pence for ``battery_j`` J at the battery terminals, charged from the grid."""
        grid_j = battery_j / self.charging_efficiency
        return grid_j / J_PER_MWH * electricity_gbp_per_mwh * PENCE_PER_GBP

    def shev_restore_fuel_g(self, delta_soc: float, energy_per_soc_j: float) -> float:
        """Fuel [g] that restores a SOC change ``delta_soc`` (negative: SOC fell → fuel > 0)."""
        if self.shev_soc_value == "none":
            return 0.0
        deficit_j = -delta_soc * energy_per_soc_j
        ps_output_j = deficit_j / self.shev_charge_path_efficiency
        return self.shev_marginal_fuel_g_per_kj / 1000.0 * ps_output_j


@dataclass(frozen=True)
class TripCost:
    """The cost of one trip in pence, each part apart."""

    pence_fuel: float  # petrol burnt (CV, sHEV); 0 for the BEV
    pence_elec: float  # grid electricity (BEV); 0 for CV and sHEV; negative if net regeneration
    pence_total: float  # pence_fuel + pence_elec
    pence_soc_correction: float  # sHEV: value of the net SOC change (+ SOC fell); else 0
    pence_total_soc_corrected: float  # pence_total + pence_soc_correction
    negative: bool  # pence_total < 0 (a BEV that regenerated more than it used)
    vtype: str = ""
    period: str = ""


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def trip_cost(vtype: str, fuel_g: float, elec_J: float, soc_start: float | None,
              soc_end: float | None, price: PricePoint, model: CostModel, *,
              shev_battery_energy_per_soc_j: float | None = None) -> TripCost:
    """The cost of one trip of a ``vtype`` vehicle at ``price``.

    - ``fuel_g`` [g]: petrol burnt (CV, sHEV; must be 0 for a BEV).
    - ``elec_J`` [J]: energy drawn at the battery terminals (BEV; must be 0 for a CV; for the
      sHEV it is not priced, its battery is valued through the SOC change).
    - ``soc_start``, ``soc_end`` [-]: used only for the sHEV with ``shev_soc_value="fuel"``.
    - ``shev_battery_energy_per_soc_j`` [J per unit SOC]: default :func:`shev_energy_per_soc_j`
      of the default pack; pass the run's own pack.

    Formulas and units: see the module docstring. Raises ConfigError for an unknown type, a
    non-finite or negative fuel, or a price the vehicle needs that the period lacks.
    """
    if vtype not in VEHICLE_TYPES:
        raise ConfigError(f"unknown vehicle type {vtype!r}; known: {', '.join(VEHICLE_TYPES)}")
    fuel_g = _finite("fuel_g", fuel_g)
    elec_J = _finite("elec_J", elec_J)
    if fuel_g < 0:
        raise ConfigError(f"fuel_g must be >= 0, got {fuel_g}")

    pence_fuel = pence_elec = pence_soc = 0.0
    if vtype in ("cv", "shev"):
        if vtype == "cv" and elec_J != 0:
            raise ConfigError(f"a CV has no traction battery, got elec_J={elec_J}")
        if price.petrol_p_per_l is None:
            raise ConfigError(
                f"period {price.period!r} has no petrol price; cannot price a {vtype}")
        pence_fuel = model.fuel_pence(fuel_g, price.petrol_p_per_l)
        if vtype == "shev" and model.shev_soc_value == "fuel":
            s0 = _finite("soc_start", soc_start)
            s1 = _finite("soc_end", soc_end)
            for name, s in (("soc_start", s0), ("soc_end", s1)):
                if not 0 <= s <= 1:
                    raise ConfigError(f"{name} must lie in [0, 1], got {s}")
            e_soc = (shev_energy_per_soc_j() if shev_battery_energy_per_soc_j is None
                     else _finite("shev_battery_energy_per_soc_j", shev_battery_energy_per_soc_j))
            if e_soc <= 0:
                raise ConfigError(f"shev_battery_energy_per_soc_j must be > 0, got {e_soc}")
            pence_soc = model.fuel_pence(model.shev_restore_fuel_g(s1 - s0, e_soc),
                                         price.petrol_p_per_l)
    else:  # bev
        if fuel_g != 0:
            raise ConfigError(f"a BEV burns no fuel, got fuel_g={fuel_g}")
        if price.electricity_gbp_per_mwh is None:
            raise ConfigError(
                f"period {price.period!r} has no electricity price; cannot price a bev")
        pence_elec = model.elec_pence(elec_J, price.electricity_gbp_per_mwh)

    total = pence_fuel + pence_elec
    return TripCost(pence_fuel=pence_fuel, pence_elec=pence_elec, pence_total=total,
                    pence_soc_correction=pence_soc, pence_total_soc_corrected=total + pence_soc,
                    negative=total < 0, vtype=vtype, period=price.period)


@dataclass(frozen=True)
class FleetCost:
    """Per-type aggregate of trip costs [pence]."""

    vtype: str
    n: int
    mean_pence: float
    std_pence: float  # sample standard deviation (n − 1); nan when n == 1
    n_negative: int  # trips with a negative cost


def _get(row: Any, name: str) -> Any:
    if isinstance(row, Mapping):
        if name not in row:
            raise ConfigError(f"cost row has no {name!r}: {row!r}")
        return row[name]
    if not hasattr(row, name):
        raise ConfigError(f"cost row has no {name!r}: {row!r}")
    return getattr(row, name)


def fleet_mean_cost(rows: Iterable[TripCost | Mapping[str, Any]],
                    field: str = "pence_total") -> dict[str, FleetCost]:
    """Mean, sample std and count of ``field`` per vehicle type, in VEHICLE_TYPES order.

    ``rows`` are TripCosts or mappings with ``vtype`` and ``field`` (and optionally ``period``);
    use ``field="pence_total_soc_corrected"`` for the SOC-corrected sHEV cost. Rows of more than
    one period raise ConfigError: average one period at a time.
    """
    values: dict[str, list[float]] = {}
    periods: set[str] = set()
    for row in rows:
        vtype = _get(row, "vtype")
        if vtype not in VEHICLE_TYPES:
            raise ConfigError(f"unknown vehicle type {vtype!r} in cost rows")
        period = row.get("period", "") if isinstance(row, Mapping) else getattr(row, "period", "")
        if period:
            periods.add(period)
        values.setdefault(vtype, []).append(_finite(field, _get(row, field)))
    if len(periods) > 1:
        raise ConfigError(f"cost rows mix periods {sorted(periods)}; aggregate one at a time")
    out: dict[str, FleetCost] = {}
    for vtype in VEHICLE_TYPES:
        xs = values.get(vtype)
        if not xs:
            continue
        n = len(xs)
        mean = math.fsum(xs) / n
        std = math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (n - 1)) if n > 1 else math.nan
        out[vtype] = FleetCost(vtype=vtype, n=n, mean_pence=mean, std_pence=std,
                               n_negative=sum(x < 0 for x in xs))
    return out


def mean_cost_gap(fleet: Mapping[str, FleetCost], a: str = "shev", b: str = "bev") -> float:
    """``mean_a / mean_b − 1``: 0.30 means type ``a`` costs 30 % more than ``b`` on average."""
    for t in (a, b):
        if t not in fleet:
            raise ConfigError(f"no {t!r} trips in the fleet aggregate")
    if fleet[b].mean_pence <= 0:
        raise ConfigError(
            f"mean {b} cost is {fleet[b].mean_pence} p; a gap relative to it is undefined")
    return fleet[a].mean_pence / fleet[b].mean_pence - 1.0


def shev_bev_ratio_factor(from_price: PricePoint, to_price: PricePoint) -> float:
    """Factor by which a fuel-priced / electricity-priced cost ratio of fixed trips changes.

    ``(petrol_to / elec_to) / (petrol_from / elec_from)``: 0.718 from Oct 2021 to Oct 2022 and
    0.75 from the derived 2021 Q4 (= 1.14 / 1.52). Holds for the SOC-corrected sHEV cost too,
    since it is also priced in petrol.
    """
    ra, rb = from_price.petrol_to_electricity, to_price.petrol_to_electricity
    if ra is None or rb is None:
        raise ConfigError(f"periods {from_price.period!r} and {to_price.period!r} both need "
                          "a petrol and an electricity price")
    return rb / ra
