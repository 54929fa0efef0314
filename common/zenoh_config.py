"""The one place that builds Zenoh configurations: loopback TCP by default, no scouting.

Every process of a run talks to a router over ``tcp/127.0.0.1:<port>``. Multicast and
gossip scouting are switched off everywhere, so a session never discovers (or is discovered
by) anything it was not told about, and a client or peer listens nowhere (Zenoh's default peer
listens on ``tcp/[::]:0``; these configs replace that with an empty list). A router may also
connect to other routers (``connect``): a mesh of routers, one per host, that Zenoh keeps
retrying to reach (never gives up, never exits for an unreachable peer).

A configuration is first a plain dict, printable as JSON5 text (``--print-config``), and only
then a ``zenoh.Config``.

Use::

    port = free_port()
    router = router_config(port)                    # mode router, listen tcp/127.0.0.1:port
    linked = router_config(free_port(), connect=[endpoint_for(port)])   # linked to the first
    client = client_config(endpoint_for(port))      # mode client, connect to it, listen nowhere
    print(config_text(client_config_dict(endpoint_for(port))))
    listener, connector = peer_pair_configs()       # two peers for in-process tests
    router_config(port, security=materials)         # a secure run (common/zenoh_security.py)
    client_config(endpoint, security=materials.node("v01"))

Endpoints are validated by :func:`check_endpoint`. By default only ``tcp/127.0.0.1:<port>``
passes; anything else raises :class:`~signalfree.common.errors.ConfigError`. One explicit
opt-in, ``allow_remote=True`` (the ``--allow-remote`` flag of ``signalfree router`` and of the
node commands; docker-compose and real multi-host deployments only, never a default, never in
tests), also accepts another IPv4 address or a hostname (``tcp/router:7447``,
``tcp/10.0.0.2:7447``), and, for a router's listen endpoint only, ``tcp/0.0.0.0:<port>``
(every interface). No other protocol, no IPv6, no multicast address and no endpoint option
(``#iface=...``) is ever accepted.
"""

from __future__ import annotations

import copy
import ipaddress
import json
import re
import socket
from collections.abc import Iterable
from typing import Any

import zenoh

from signalfree.common.bus import MAX_PAYLOAD_BYTES
from signalfree.common.errors import ConfigError
from signalfree.common.zenoh_security import (
    Materials,
    NodeSecurity,
    client_part,
    merge,
    router_part,
)

LOOPBACK = "127.0.0.1"
ANY_INTERFACE = "0.0.0.0"  # a router's listen endpoint, with allow_remote only
ALLOW_REMOTE_FLAG = "--allow-remote"  # the one opt-in, as the CLI spells it (error messages)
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

# A router's links to other routers: retried for ever (timeout -1), never a reason to exit, at
# Zenoh's default pace (1 s, doubling to at most 4 s) made explicit so --print-config shows it.
_ROUTER_CONNECT_RETRY: dict[str, Any] = {
    "timeout_ms": -1,
    "exit_on_failure": False,
    "retry": {"period_init_ms": 1000, "period_max_ms": 4000, "period_increase_factor": 2},
}


# A client's reconnection to its router after the link went (a router that crashed and came
# back): retried every 0.1 s, doubling to at most 0.5 s, so a client is back within about
# 0.5 s of its router (measured: Zenoh's default pace took 3.8 s after a 3 s outage).
RECONNECT_PERIOD_MAX_S = 0.5
_CLIENT_RETRY: dict[str, Any] = {
    "period_init_ms": 100, "period_max_ms": round(RECONNECT_PERIOD_MAX_S * 1000),
    "period_increase_factor": 2,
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


def check_endpoint(endpoint: str, *, allow_remote: bool = False,
                   listen: bool = False) -> str:
    """Return ``endpoint`` if it may be used, else raise ConfigError (one line). The protocol
    is ``tcp``, or ``tls`` for a secure run (``common/zenoh_security.py``).

    Always: ``tcp/127.0.0.1:<port>``. With ``allow_remote`` (the ``--allow-remote`` opt-in)
    also ``tcp/<IPv4 address>:<port>`` and ``tcp/<hostname>:<port>``, and, when ``listen``
    (a router's own listen endpoint), ``tcp/0.0.0.0:<port>``. Never another protocol, IPv6, a
    multicast or broadcast address, ``localhost`` (use 127.0.0.1) or an endpoint option.
    """
    if not isinstance(endpoint, str):
        raise ConfigError(f"endpoint must be a string, got {type(endpoint).__name__}")
    m = _ENDPOINT.match(endpoint)
    if m is None:
        raise ConfigError(f"endpoint {endpoint!r} does not parse: expected tcp/<host>:<port>, "
                          f"e.g. tcp/127.0.0.1:7447")
    host, port = m.group("host"), int(m.group("port"))
    _check_port(port)
    if host == LOOPBACK:
        return endpoint
    try:
        address = ipaddress.IPv4Address(host)
    except ValueError:
        address = None
    if address is None and not (_HOSTNAME.match(host) and host.lower() != "localhost"):
        raise ConfigError(f"endpoint {endpoint!r} does not parse: {host!r} is neither an IPv4 "
                          f"address nor a hostname (use tcp/127.0.0.1:<port> on this machine)")
    if address is not None and (address.is_multicast or address == ipaddress.IPv4Address(
            "255.255.255.255")):
        raise ConfigError(f"endpoint {endpoint!r}: a multicast or broadcast address is never "
                          f"an endpoint")
    if address is not None and address.is_unspecified and not listen:
        raise ConfigError(f"endpoint {endpoint!r}: 0.0.0.0 is only a router's listen address, "
                          f"nothing to connect to")
    if not allow_remote:
        raise ConfigError(f"endpoint {endpoint!r} is off 127.0.0.1: only tcp/127.0.0.1:<port> "
                          f"is allowed unless you opt in with {ALLOW_REMOTE_FLAG}")
    return endpoint


def port_of(endpoint: str) -> int:
    """The port of a valid endpoint."""
    return int(endpoint.rsplit(":", 1)[1])


# The largest message a router takes in [bytes]. Zenoh's default (1 GiB) let one 4 MB payload
# stall every link it crossed for seconds and left deterministic runs waiting for relays that
# never came (benchmarks/attacks.py). Above this a message is dropped where it enters the
# router (the sender's link stays up; Zenoh logs it at the router, no node sees it); between
# the bus's MAX_PAYLOAD_BYTES (256 KiB) and this it is delivered and counted ``oversized``.
ROUTER_MAX_MESSAGE_BYTES = 4 * MAX_PAYLOAD_BYTES


def router_config_dict(port: int | None = None, *, listen: str | None = None,
                       connect: Iterable[str] = (),
                       allow_remote: bool = False,
                       security: Materials | None = None) -> dict[str, Any]:
    """Mode router, listening on ``tcp/127.0.0.1:<port>`` (or on ``listen``), and linked to
    the routers at ``connect`` (none by default), which Zenoh retries for ever.

    Give exactly one of ``port`` and ``listen``. Every endpoint passes :func:`check_endpoint`
    with ``allow_remote`` (``listen`` as a listen endpoint, so ``tcp/0.0.0.0:<port>`` is
    possible with the opt-in). A ``connect`` endpoint given twice, or equal to the router's
    own listen endpoint, is a ConfigError. ``security``: a run's materials
    (``zenoh_security``): usrpwd, access control, and with TLS a ``tls/`` endpoint (``port``
    then gives ``tls/127.0.0.1:<port>``).
    """
    if (port is None) == (listen is None):
        raise ConfigError("give exactly one of port and listen")
    if isinstance(connect, str):  # one endpoint, not its characters
        raise ConfigError("connect must be a list of endpoints, not a string")
    scheme = security.router.scheme if security is not None else "tcp"
    endpoint = endpoint_for(port, scheme=scheme) if listen is None else check_endpoint(
        listen, allow_remote=allow_remote, listen=True)
    peers = [check_endpoint(e, allow_remote=allow_remote) for e in connect]
    twice = sorted({e for e in peers if peers.count(e) > 1})
    if twice:
        raise ConfigError(f"connect endpoint(s) given twice: {', '.join(twice)}")
    if endpoint in peers:
        raise ConfigError(f"a router cannot connect to its own listen endpoint {endpoint}")
    config = {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "connect": {"endpoints": peers, **copy.deepcopy(_ROUTER_CONNECT_RETRY)},
        "scouting": copy.deepcopy(_SCOUTING),
        # the router refuses to reassemble a message above this: see ROUTER_MAX_MESSAGE_BYTES
        "transport": {"link": {"rx": {"max_message_size": ROUTER_MAX_MESSAGE_BYTES}}},
    }
    return config if security is None else merge(config, router_part(security))


def client_config_dict(endpoint: str, *, mode: str = "client",
                       allow_remote: bool = False,
                       security: NodeSecurity | None = None) -> dict[str, Any]:
    """Mode ``client`` (default) or ``peer``, connecting to ``endpoint``, listening nowhere.
    ``allow_remote``: see :func:`check_endpoint`. ``security``: the node's credentials
    (``zenoh_security``); the endpoint's protocol must then match them (``tls/`` with TLS)."""
    if mode not in CLIENT_MODES:
        raise ConfigError(f"mode must be one of {CLIENT_MODES}, got {mode!r}")
    endpoint = check_endpoint(endpoint, allow_remote=allow_remote)
    if security is not None and not endpoint.startswith(security.scheme + "/"):
        raise ConfigError(f"{security.name}: endpoint {endpoint} does not match its "
                          f"credentials (TLS {'on' if security.tls else 'off'}: use "
                          f"{security.scheme}/...)")
    config = {
        "mode": mode,
        "connect": {"endpoints": [endpoint], "retry": copy.deepcopy(_CLIENT_RETRY)},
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
                  connect: Iterable[str] = (), allow_remote: bool = False,
                  security: Materials | None = None) -> zenoh.Config:
    """See :func:`router_config_dict`."""
    return to_zenoh(router_config_dict(port, listen=listen, connect=connect,
                                       allow_remote=allow_remote, security=security))


def client_config(endpoint: str, *, mode: str = "client", allow_remote: bool = False,
                  security: NodeSecurity | None = None) -> zenoh.Config:
    """See :func:`client_config_dict`."""
    return to_zenoh(client_config_dict(endpoint, mode=mode, allow_remote=allow_remote,
                                       security=security))


def peer_pair_configs(port: int | None = None) -> tuple[zenoh.Config, zenoh.Config]:
    """Two peer configs for in-process tests: the first listens on ``port`` (a free one by
    default), the second connects to it. Open the first before the second."""
    port = free_port() if port is None else _check_port(port)
    return (to_zenoh(peer_listener_dict(port)),
            to_zenoh(client_config_dict(endpoint_for(port), mode="peer")))
