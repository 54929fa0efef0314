"""Does Zenoh's cost per message grow with the sessions that came and went?

An hour of traffic opens and closes one client session per CAV (about 2,800), and the
coordinator's, the recorder's and the launcher's (router's) CPU per CAV-step grows over a long
run (``python benchmarks/scaling.py --cases 600s --profile``: about 1.6 times from the first
to the last tenth of 473 CAVs) while the agents' stays flat. This isolates that: one router
and one subscriber session (a recorder's ``subscribe_sequenced`` on a wildcard) in this
process, and a stream of short-lived client sessions, each publishing ``--messages`` on its
own key and then closing, as an agent does. It prints this process's CPU per message received
(router, subscriber session and the short-lived sessions together) for each batch of
``--batch`` sessions: a figure that rises with the sessions seen is state that outlives them.

Run: ``python benchmarks/session_churn.py [--batches 30] [--plain]`` (``--plain``: without
the recovery layer, ``SIGNALFREE_ZENOH_RECOVERY=off``'s plain publishers and subscribers).
"""

from __future__ import annotations

import argparse
import threading
import time

from signalfree.common.zenoh_bus import ZenohBus, open_router, recovery_for
from signalfree.common.zenoh_config import client_config

PAYLOAD = b"x" * 800  # [bytes] about a plan's size
TIMEOUT_S = 30.0  # [s wall] a safety net on the wait for each session's messages


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=30)
    ap.add_argument("--batch", type=int, default=20, help="sessions per batch")
    ap.add_argument("--messages", type=int, default=40, help="messages per session")
    ap.add_argument("--plain", action="store_true", help="no recovery layer")
    args = ap.parse_args()
    recovery = None if args.plain else recovery_for(20.0, 1.0, 81)
    received = [0]
    cond = threading.Condition()

    def on_message(key: str, payload: bytes, sn: int | None) -> None:
        with cond:
            received[0] += 1
            cond.notify_all()

    with open_router() as router, \
            ZenohBus.open(client_config(router.endpoint), recovery) as subscriber:
        subscriber.subscribe_sequenced("churn/**", on_message)
        sent = 0
        print(f"{'sessions seen':>13} {'CPU per message [ms]':>21}")
        for batch in range(args.batches):
            cpu0 = time.process_time()
            for j in range(args.batch):
                i = batch * args.batch + j
                with ZenohBus.open(client_config(router.endpoint), recovery) as publisher:
                    for _ in range(args.messages):
                        publisher.publish(f"churn/v{i}/plan", PAYLOAD)
                    sent += args.messages
                    with cond:  # its messages are in before it closes, as an agent lingers
                        cond.wait_for(lambda: received[0] >= sent, TIMEOUT_S)
            per = (time.process_time() - cpu0) / (args.batch * args.messages)
            print(f"{(batch + 1) * args.batch:>13} {1e3 * per:>21.3f}", flush=True)


if __name__ == "__main__":
    main()
