"""The two metadata records every run log carries, so a log can be audited and re-run from itself.

- ``scenario``: L, S, ds, Np, t_delta, a_min, v_min, v_max, v_bar, seed, rate_veh_h_lane, fleet,
  the vehicle list (vid, vtype, direction, arrival time, admission time, v0) and the full
  scenario (``scenario`` key) — every value a JSON string (MCAP metadata values are strings).
- ``params``: every parameter group of :class:`~signalfree.common.params.Params` (road, body,
  shev, cv, bev, weights, solver) as JSON, the run mode and the software version.

Use::

    writer.add_metadata("scenario", scenario_record(scenario, params))
    writer.add_metadata("params", params_record(params, mode="sim"))
    scenario, params = load_run(reader.metadata())
"""

from __future__ import annotations

from typing import Any, Mapping

from signalfree.common.errors import LogError
from signalfree.common.params import Params
from signalfree.common.scenario import Scenario
from signalfree.common.version import __version__
from signalfree.launch.recording import metadata_values, scenario_metadata


def scenario_record(scenario: Scenario, params: Params) -> dict[str, str]:
    road = params.road
    return scenario_metadata({
        "L": road.control_zone_m, "S": road.merging_zone_m, "ds": road.ds_m,
        "Np": road.horizon_steps, "t_delta": road.t_delta_s, "a_min": road.a_min_mps2,
        "v_min": road.v_min_mps, "v_max": road.v_max_mps, "v_bar": road.v_exit_mps,
        "seed": scenario.seed, "rate_veh_h_lane": scenario.rate_veh_h_lane,
        "fleet": scenario.fleet,
        "vehicles": [{"vid": v.vid, "vtype": v.vtype, "direction": v.direction,
                      "arrival_s": v.arrival_s, "admit_s": v.admit_s, "v0_mps": v.v0_mps}
                     for v in scenario.vehicles],
        "scenario": scenario.to_dict(),
    })


def params_record(params: Params, *, mode: str = "sim", extra: Mapping[str, Any] | None = None
                  ) -> dict[str, str]:
    data: dict[str, Any] = dict(params.to_dict())
    data["mode"] = mode
    data["software_version"] = __version__
    data.update(extra or {})
    return scenario_metadata(data)


def load_run(metadata: Mapping[str, Mapping[str, str]]) -> tuple[Scenario, Params]:
    """The scenario and parameters a log was made with (LogError if they are not there)."""
    if "scenario" not in metadata or "params" not in metadata:
        raise LogError("the log has no 'scenario' and 'params' metadata records")
    sc = metadata_values(metadata["scenario"])
    pr = metadata_values(metadata["params"])
    if "scenario" not in sc:
        raise LogError("the 'scenario' metadata record has no full scenario")
    groups = {k: v for k, v in pr.items() if k in Params.__dataclass_fields__}
    return Scenario.from_dict(sc["scenario"]), Params.from_dict(groups)
