"""schemathesis hooks of tests/test_openapi.py and `make soak` (SCHEMATHESIS_HOOKS).

The crop box's near corner must be below its far corner on every axis
(RenderRequest: 422 otherwise, and the document says so), a rule across two
fields that no JSON schema can state.  Generated frames get their corners put in
order so that a schema-valid case is a valid one; every other field is left as
generated, and a case that is invalid on purpose (negative data) is left alone.
"""

from __future__ import annotations

import schemathesis

DEFAULT = {"clip_min": [0.0, 0.0, 0.0], "clip_max": [1.0, 1.0, 1.0]}


def _corner(v, name: str):
    if v is None:
        return DEFAULT[name]
    if isinstance(v, list) and len(v) == 3 and all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                                   and 0 <= c <= 1 for c in v):
        return v
    return None  # not a corner: negative data, for the service to refuse


def _ordered(params):
    if not isinstance(params, dict) or ("clip_min" not in params and "clip_max" not in params):
        return params
    lo, hi = _corner(params.get("clip_min"), "clip_min"), _corner(params.get("clip_max"), "clip_max")
    if lo is None or hi is None:
        return params
    pairs = [sorted((a, b)) if a != b else (0.0, 1.0) for a, b in zip(lo, hi)]
    return {**params, "clip_min": [a for a, _ in pairs], "clip_max": [b for _, b in pairs]}


@schemathesis.hook
def map_query(ctx, query):
    return _ordered(query)


@schemathesis.hook
def map_body(ctx, body):
    return _ordered(body)
