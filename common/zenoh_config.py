"""The one place that builds Zenoh configurations: loopback TCP only, no scouting.

Every process of a run talks to one router over ``tcp/127.0.0.1:<port>``. Multicast and
gossip scouting are switched off everywhere, so a session never discovers (or is discovered
by) anything it was not told about, and a client or peer listens nowhere (Zenoh's default peer
listens on ``tcp/[::]:0``; these configs replace that with an empty list).

A configuration is first a plain dict, printable as JSON5 text (``--print-config``), and only
then a ``zenoh.Config``.

Use::

    port = free_port()
    router = router_config(port)                    # mode router, listen tcp/127.0.0.1:port
    client = client_config(endpoint_for(port))      # mode client, connect to it, listen nowhere
    print(config_text(client_config_dict(endpoint_for(port))))
    listener, connector = peer_pair_configs()       # two peers for in-process tests
    router_config(port, security=materials)         # a secure run (common/zenoh_security.py)
    client_config(endpoint, security=materials.node("v01"))

Endpoints are validated: anything other than ``tcp/127.0.0.1:<port>`` raises
:class:`~signalfree.common.errors.ConfigError`. Two flags exist for docker-compose only, where
each process runs in its own container: ``allow_hostname=True`` accepts a service name
(``tcp/router:7447``) to connect to, ``allow_any_interface=True`` lets the router listen on
``tcp/0.0.0.0:<port>`` inside its container. Nothing else (tests, ``signalfree run``) sets them.
"""

from __future__ import annotations

import copy
import json
import re
import socket
from typing import Any

import zenoh

from signalfree.common.errors import ConfigError
from signalfree.common.zenoh_security import (
    Materials,
    NodeSecurity,
    client_part,
    merge,
    router_part,
)

LOOPBACK = "127.0.0.1"
ANY_INTERFACE = "0.0.0.0"  # docker-compose only, see the module docstring
CLIENT_MODES = ("client", "peer")

_ENDPOINT = re.compile(r"^(?P<scheme>tcp|tls)/(?P<host>[^:/?#\[\]]+):(?P<port>[0-9]{1,5})$")
_HOSTNAME = re.compile(r"^[A-Za-z](?:[A-Za-z0-9\-]{0,62})(?:\.[A-Za-z0-9\-]{1,63})*$")

# Scouting off in both forms: no multicast hellos, no gossip about other peers' locators.
# ``delay: 0``: with nothing to scout, Zenoh's default wait (measured: 0.5 s for every router
# open with zenoh 1.10.2) only slows start-up.
_SCOUTING: dict[str, Any] = {
    "delay": 0,
    "multicast": {"enabled": False},
    "gossip": {"enabled": False},
}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0, read, close).

    Another process may take it before Zenoh binds it: callers that open a listener retry
    with a new port when the bind fails (``zenoh_bus.open_router`` does).
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((LOOPBACK, 0))
        return int(sock.getsockname()[1])


def _check_port(port: object) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ConfigError(f"port must be an integer in 1..65535, got {port!r}")
    return port


def endpoint_for(port: int, host: str = LOOPBACK, scheme: str = "tcp") -> str:
    """``tcp/127.0.0.1:<port>`` (``scheme="tls"``: ``tls/127.0.0.1:<port>``)."""
    if scheme not in ("tcp", "tls"):
        raise ConfigError(f"scheme must be tcp or tls, got {scheme!r}")
    return f"{scheme}/{host}:{_check_port(port)}"


def check_endpoint(endpoint: str, *, allow_hostname: bool = False,
                   allow_any_interface: bool = False) -> str:
    """Return ``endpoint`` if it is ``tcp/127.0.0.1:<port>`` (or ``tls/...``: a secure
    run), else raise ConfigError.

    ``allow_hostname`` (docker-compose only) also accepts ``tcp/<service-name>:<port>``;
    ``allow_any_interface`` (docker-compose router only) also accepts ``tcp/0.0.0.0:<port>``.
    No other address, protocol or endpoint option (``#iface=...``) is ever accepted.
    """
    if not isinstance(endpoint, str):
        raise ConfigError(f"endpoint must be a string, got {type(endpoint).__name__}")
    m = _ENDPOINT.match(endpoint)
    if m is None:
        raise ConfigError(f"endpoint {endpoint!r} is not of the form tcp/127.0.0.1:<port>")
    host, port = m.group("host"), int(m.group("port"))
    _check_port(port)
    if host == LOOPBACK:
        return endpoint
    if host == ANY_INTERFACE and allow_any_interface:
        return endpoint
    if allow_hostname and _HOSTNAME.match(host) and host.lower() != "localhost":
        return endpoint
    raise ConfigError(
        f"endpoint {endpoint!r}: only tcp/127.0.0.1:<port> is allowed"
        + ("" if allow_hostname else " (service hostnames only with allow_hostname, for "
                                     "docker-compose)"))


def port_of(endpoint: str) -> int:
    """The port of a valid endpoint."""
    return int(endpoint.rsplit(":", 1)[1])


def router_config_dict(port: int | None = None, *, listen: str | None = None,
                       allow_any_interface: bool = False,
                       security: Materials | None = None) -> dict[str, Any]:
    """Mode router, listening on ``tcp/127.0.0.1:<port>`` (or on ``listen``), connecting nowhere.

    Give exactly one of ``port`` and ``listen``; ``listen`` must pass :func:`check_endpoint`
    (``tcp/0.0.0.0:<port>`` only with ``allow_any_interface``, for docker-compose).
    ``security``: a run's materials (``zenoh_security``): usrpwd, access control, and with
    TLS a ``tls/`` endpoint (``port`` then gives ``tls/127.0.0.1:<port>``).
    """
    if (port is None) == (listen is None):
        raise ConfigError("give exactly one of port and listen")
    scheme = security.router.scheme if security is not None else "tcp"
    endpoint = endpoint_for(port, scheme=scheme) if listen is None else check_endpoint(
        listen, allow_any_interface=allow_any_interface)
    config = {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "connect": {"endpoints": []},
        "scouting": copy.deepcopy(_SCOUTING),
    }
    return config if security is None else merge(config, router_part(security))


def client_config_dict(endpoint: str, *, mode: str = "client",
                       allow_hostname: bool = False,
                       security: NodeSecurity | None = None) -> dict[str, Any]:
    """Mode ``client`` (default) or ``peer``, connecting to ``endpoint``, listening nowhere.
    ``security``: the node's credentials (``zenoh_security``); the endpoint's protocol must
    then match them (``tls/`` with TLS)."""
    if mode not in CLIENT_MODES:
        raise ConfigError(f"mode must be one of {CLIENT_MODES}, got {mode!r}")
    endpoint = check_endpoint(endpoint, allow_hostname=allow_hostname)
    if security is not None and not endpoint.startswith(security.scheme + "/"):
        raise ConfigError(f"{security.name}: endpoint {endpoint} does not match its "
                          f"credentials (TLS {'on' if security.tls else 'off'}: use "
                          f"{security.scheme}/...)")
    config = {
        "mode": mode,
        "connect": {"endpoints": [endpoint]},
        "listen": {"endpoints": []},
        "scouting": copy.deepcopy(_SCOUTING),
    }
    return config if security is None else merge(config, client_part(security))


def peer_listener_dict(port: int) -> dict[str, Any]:
    """A peer that listens on ``tcp/127.0.0.1:<port>`` and connects nowhere (tests)."""
    return {
        "mode": "peer",
        "listen": {"endpoints": [endpoint_for(port)]},
        "connect": {"endpoints": []},
        "scouting": copy.deepcopy(_SCOUTING),
    }


def config_text(config: dict[str, Any]) -> str:
    """The dict as JSON5 text (plain JSON is JSON5), for printing and for ``zenoh.Config``."""
    return json.dumps(config, indent=2, sort_keys=True)


def to_zenoh(config: dict[str, Any]) -> zenoh.Config:
    """A ``zenoh.Config`` from one of the dicts above."""
    try:
        return zenoh.Config.from_json5(config_text(config))
    except zenoh.ZError as exc:  # pragma: no cover - the dicts above are known-good
        raise ConfigError(f"zenoh rejected the configuration: {exc}") from exc


def router_config(port: int | None = None, *, listen: str | None = None,
                  allow_any_interface: bool = False,
                  security: Materials | None = None) -> zenoh.Config:
    """See :func:`router_config_dict`."""
    return to_zenoh(router_config_dict(port, listen=listen,
                                       allow_any_interface=allow_any_interface,
                                       security=security))


def client_config(endpoint: str, *, mode: str = "client", allow_hostname: bool = False,
                  security: NodeSecurity | None = None) -> zenoh.Config:
    """See :func:`client_config_dict`."""
    return to_zenoh(client_config_dict(endpoint, mode=mode, allow_hostname=allow_hostname,
                                       security=security))


def peer_pair_configs(port: int | None = None) -> tuple[zenoh.Config, zenoh.Config]:
    """Two peer configs for in-process tests: the first listens on ``port`` (a free one by
    default), the second connects to it. Open the first before the second."""
    port = free_port() if port is None else _check_port(port)
    return (to_zenoh(peer_listener_dict(port)),
            to_zenoh(client_config_dict(endpoint_for(port), mode="peer")))
