"""The live Foxglove view (launch/foxglove_live.serve_live) over an in-memory bus."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import threading
from pathlib import Path

import pytest

from signalfree.common.bus import InMemoryBus
from signalfree.common.errors import ConfigError, SignalfreeError
from signalfree.common.keys import RunKeys
from signalfree.common.messages import PlanMessage
from signalfree.common.params import Params
from signalfree.common.zenoh_config import free_port
from signalfree.launch.foxglove_live import serve_live


def plan(vid: str, k: int, status: str = "optimal") -> PlanMessage:
    pred = () if status == "exit" else (0.1 * k, 0.1 * k + 0.2)
    return PlanMessage(vid=vid, order=1, direction="E", vtype="bev", k=k, t=0.1 * k, v=8.0,
                       fuel_g=0.0, elec_J=10.0 * k, soc=0.6, pred_t=pred,
                       pred_E=tuple(1e4 for _ in pred), solve_ms=1.0, status=status, pid=1)


class Live:
    """serve_live in a thread, stopped and joined at the end."""

    def __init__(self, bus, keys, port):
        self.stop, self.ready = threading.Event(), threading.Event()
        self.result, self.error = None, None
        self.thread = threading.Thread(target=self._run, args=(bus, keys, port), daemon=True)

    def _run(self, bus, keys, port):
        try:
            self.result = serve_live(bus, keys, port=port, params=Params(),
                                     stop_event=self.stop, ready=self.ready, refresh_s=0.2)
        except BaseException as exc:  # noqa: BLE001 - reported to the test thread
            self.error = exc
            self.ready.set()

    def __enter__(self):
        self.thread.start()
        assert self.ready.wait(10), "serve_live did not become ready"
        if self.error is not None:
            raise self.error
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(10)
        assert not self.thread.is_alive()


class WsClient:
    """Just enough of a WebSocket client to read the server's text frames."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=30)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            "Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n".encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            self.buf += self.sock.recv(4096)
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 101"), head

    def _need(self, n: int) -> None:
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk

    def frame(self) -> tuple[int, bytes]:
        self._need(2)
        opcode, n, off = self.buf[0] & 0x0F, self.buf[1] & 0x7F, 2
        if n == 126:
            self._need(4)
            n, off = struct.unpack(">H", self.buf[2:4])[0], 4
        elif n == 127:
            self._need(10)
            n, off = struct.unpack(">Q", self.buf[2:10])[0], 10
        self._need(off + n)
        data, self.buf = self.buf[off:off + n], self.buf[off + n:]
        return opcode, data

    def advertised_until(self, topic: str) -> set[str]:
        """Topics advertised until ``topic`` is."""
        topics: set[str] = set()
        while topic not in topics:
            opcode, data = self.frame()
            if opcode == 1:
                msg = json.loads(data)
                if msg.get("op") == "advertise":
                    topics |= {c["topic"] for c in msg["channels"]}
        return topics

    def read_until_closed(self) -> None:
        """Read until the server closes the connection (raises on the socket's timeout)."""
        while self.sock.recv(65536):
            pass

    def close(self):
        self.sock.close()


def listening_addresses(port: int) -> set[str]:
    """Local addresses listening on TCP ``port`` (Linux /proc/net/tcp, IPv4 and IPv6)."""
    out = set()
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, hex_port = local.split(":")
            if int(hex_port, 16) == port and state == "0A":  # LISTEN
                out.add(addr)
    return out


def test_serves_on_loopback_and_shows_plans():
    port = free_port()
    keys = RunKeys("live1")
    client = None
    try:
        with InMemoryBus() as bus, Live(bus, keys, port) as live:
            if Path("/proc/net/tcp").exists():
                assert listening_addresses(port) == {"0100007F"}  # 127.0.0.1, nothing else
            client = WsClient(port)
            first = client.advertised_until("/scene/vehicles")
            assert {"/scene/intersection", "/tf"} <= first
            bus.publish(keys.plan("v01"), plan("v01", 0).encode())
            bus.publish(keys.plan("v01"), plan("v01", 1).encode())
            bus.publish(keys.plan("v01"), b"\xc1 not msgpack")
            bus.publish(keys.relay("v02"), plan("v01", 1).encode())  # not a plan key
            bus.publish(keys.plan("v01"), plan("v01", 80, "exit").encode())
            assert "/cav/v01/state" in client.advertised_until("/cav/v01/state")
        # stopped (serve_live returned): the server hangs up on its client, seen here as the
        # end of the stream (the socket's timeout, 30 s, only bounds a hang). Not "the port
        # refuses connections": foxglove-sdk closes its listener asynchronously after stop().
        client.read_until_closed()
    finally:
        if client is not None:
            client.close()
    stats = live.result
    assert (stats.port, stats.plans, stats.undecodable, stats.vehicles) == (port, 3, 1, 1)


def test_port_zero_picks_a_free_port():
    with InMemoryBus() as bus, Live(bus, RunKeys("live2"), 0) as live:
        pass
    assert live.result.port > 0 and live.result.plans == 0


def test_a_taken_port_is_an_error():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(SignalfreeError, match="cannot serve Foxglove"):
            serve_live(InMemoryBus(), RunKeys("live3"), port=port, params=Params(),
                       stop_event=threading.Event())


@pytest.mark.parametrize("port", [-1, 70000, "8765", True])
def test_bad_port_is_a_config_error(port):
    with pytest.raises(ConfigError):
        serve_live(InMemoryBus(), RunKeys("live4"), port=port, params=Params(),
                   stop_event=threading.Event())
