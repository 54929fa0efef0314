"""Build the MPC problems once, before agent processes are forked from a fork server.

``signalfree run`` starts a multiprocessing fork server with this module preloaded: importing
it imports cvxpy and canonicalises one MPC per vehicle type (with the run's parameters, passed
in the environment variable ``SIGNALFREE_PREWARM_PARAMS`` as JSON), so every agent forked from
the server starts with its problem already built (~1 s of import and build saved per agent).
The server process never opens a Zenoh session: agents open their own after the fork.

Use (in the agent process)::

    mpc = prewarm.take_mpc("shev", params)   # the prebuilt one if params match, else a new one
"""

from __future__ import annotations

import json
import os

from signalfree.common.params import Params
from signalfree.common.vocabulary import VEHICLE_TYPES
from signalfree.vehicle_agent.mpc import LocalMpc

ENV_PARAMS = "SIGNALFREE_PREWARM_PARAMS"

_PARAMS: Params | None = None
_MPCS: dict[str, LocalMpc] = {}


def _build() -> None:
    global _PARAMS
    text = os.environ.get(ENV_PARAMS)
    if text is None:
        return
    _PARAMS = Params.from_dict(json.loads(text))
    for vtype in VEHICLE_TYPES:
        _MPCS[vtype] = LocalMpc(vtype, _PARAMS)


def take_mpc(vtype: str, params: Params) -> LocalMpc:
    """The prebuilt MPC for ``vtype`` if it was built with ``params`` (each forked child has
    its own copy), else a freshly built one."""
    mpc = _MPCS.get(vtype)
    if mpc is not None and _PARAMS == params:
        mpc.reset()
        return mpc
    return LocalMpc(vtype, params)


_build()
