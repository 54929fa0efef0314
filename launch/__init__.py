"""signalfree.launch: the CLI, the processes of a run, the log tools and the study.

For Python users the one entry point to a recorded run is :func:`open_log`::

    from signalfree.launch import open_log

    with open_log("signalfree-r1a2b3c4.mcap") as log:
        print(log.assessment().ok, log.assessment().mean_travel_time_s)
        df = log.to_pandas()

(``launch/logs.py`` documents the rest.) It is imported on first use, so importing this
package for the CLI costs nothing.
"""

from __future__ import annotations

from typing import Any

__all__ = ["open_log", "RunLog"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from signalfree.launch import logs

        return getattr(logs, name)
    raise AttributeError(f"module 'signalfree.launch' has no attribute {name!r}")
