"""JSON has no NaN or infinity: :func:`json_safe` turns each such float into ``None``.

Use::

    from signalfree.launch.jsonsafe import json_safe
    json.dumps(json_safe(record), allow_nan=False)   # strict JSON, whatever the floats were
"""

from __future__ import annotations

import math
from typing import Any


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float, at any depth of dicts, lists and tuples, as None
    (tuples become lists)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value
