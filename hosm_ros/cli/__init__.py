"""The ``hosm-*`` command-line tools."""

import json
import math

__all__ = ["json_text"]


def _strict(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    return value


def json_text(obj) -> str:
    """``obj`` as strict JSON (RFC 8259, what jq and JavaScript read): NaN and infinities,
    the metrics that do not apply (a SISO run's pressure error), become ``null``."""
    return json.dumps(_strict(obj), allow_nan=False)
