"""Imported last by ``signalfree run``'s fork server: collect, then ``gc.freeze()``.

Everything the server preloaded (cvxpy, the built MPCs, zenoh) is moved to the collector's
permanent generation before any node is forked. A forked child then never walks those objects
in a full collection (61 ms per full collection in an agent without it, 2.5 ms with), and does
not dirty their pages by touching their GC headers, so they stay shared with the server
(copy-on-write) and count once in the run's PSS. Importing this module anywhere else only
makes the objects alive at that moment immortal for the collector; nothing else changes.
"""

from __future__ import annotations

import gc

gc.collect()
gc.freeze()
