"""Dataclasses, tuples and numpy scalars as the JSON values a run dir's files hold
(config.json, summary.json, a table's table.json)."""

from __future__ import annotations

import dataclasses
import math


def to_jsonable(obj):
    """Dataclasses, tuples and numpy scalars as JSON values; non-finite floats as None."""
    import numpy as np

    if dataclasses.is_dataclass(obj):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(x) for x in obj]
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
