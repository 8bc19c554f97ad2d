"""What a log line may show of a request's target: the one masking rule.

A query value is shown only when it cannot carry patient data or a secret:
the value of a parameter whose values are numbers, flags or one of a fixed
set (width=512, bins=128, mode=lao, converge=true, clip_min=0,0,0.5), or a
transfer function preset's name (preset=CT-Bone) -- and only when the value is
one of those (mode=Doe is masked).  What each parameter takes is read from
the API description (`query_kinds`), so a new route's parameters follow.  Every other value shows as `***`: a
key (api_key=, pacs_auth=), a session name, a DICOM attribute (PatientID=),
anything a client may fill with an identifier, and every parameter this rule
does not know.  Of a DICOMweb path neither the query nor the study and series
UIDs are shown.

The access log (uvicorn.access, and uvicorn.error's WebSocket lines) goes
through `AccessLogMask`; nothing else logs request targets.
"""

from __future__ import annotations

import logging
import math
import re
import typing
from urllib.parse import unquote_plus

MASK = "***"
_FLAGS = frozenset({"true", "false", "1", "0", "yes", "no", "on", "off"})
_QUERY = re.compile(r"\?(\S*)")
_DICOMWEB_QUERY = re.compile(r"^(/dicomweb/[^?\s]*)\?\S*")
_UID = re.compile(r"(/(?:studies|series)/)[^/?\s]+")
Check = typing.Callable[[str], bool]


def _number(text: str) -> bool:
    try:
        return not math.isnan(float(text))
    except ValueError:
        return False


def _check(schema: dict, doc: dict) -> Check | None:
    """How a value of a parameter with this JSON schema may be shown; None: never (free text)."""
    if "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[-1]
        return _check(doc.get("components", {}).get("schemas", {}).get(name, {}), doc)
    if "enum" in schema:
        return frozenset(str(v) for v in schema["enum"]).__contains__
    kind = schema.get("type")
    if kind in ("integer", "number"):
        return _number
    if kind == "boolean":
        return lambda v: v.lower() in _FLAGS
    if kind == "array":
        items = schema.get("prefixItems") or [schema.get("items", {})]
        if all(_check(i, doc) is _number for i in items):
            return lambda v: all(_number(x) for x in v.split(","))
        return None
    options = [o for o in schema.get("anyOf", []) if o.get("type") != "null"]
    if len(options) == 1:
        return _check(options[0], doc)
    return None


def query_kinds(doc: dict) -> dict[str, Check]:
    """Query name -> how its values may be shown, from the API description (`app.openapi()`): a
    parameter of numbers, flags or a fixed set, wherever it is declared (a name declared as free
    text on any route is never shown), and `preset` by the presets' names."""
    from ..transfer import preset_names

    checks: dict[str, list[Check | None]] = {}
    for ops in doc.get("paths", {}).values():
        for op in ops.values():
            for p in op.get("parameters", []) if isinstance(op, dict) else []:
                if p.get("in") == "query":
                    checks.setdefault(p["name"], []).append(_check(p.get("schema", {}), doc))
    kinds = {name: (lambda v, cs=tuple(cs): any(c(v) for c in cs))
             for name, cs in checks.items() if all(c is not None for c in cs)}
    kinds["preset"] = frozenset(preset_names()).__contains__
    return kinds


class AccessLogMask(logging.Filter):
    """Masks the string arguments of a log record (request lines, targets) by the rule above;
    `kinds` from `query_kinds(app.openapi())`."""

    def __init__(self, kinds: dict[str, Check]) -> None:
        super().__init__()
        self.kinds = kinds

    def shown(self, name: str, value: str) -> bool:
        """Whether a log line may show `name=value` as it is."""
        check = self.kinds.get(unquote_plus(name))
        return check is not None and check(unquote_plus(value))

    def mask_target(self, text: str) -> str:
        """A request line or target with every value the rule does not show masked."""
        if "/dicomweb/" in text:
            text = _UID.sub(rf"\1{MASK}", _DICOMWEB_QUERY.sub(rf"\1?{MASK}", text))
        return _QUERY.sub(lambda m: "?" + "&".join(self._pair(p) for p in m.group(1).split("&")), text)

    def _pair(self, pair: str) -> str:
        name, eq, value = pair.partition("=")
        return pair if not eq or self.shown(name, value) else f"{name}={MASK}"

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(self.mask_target(a) if isinstance(a, str) else a for a in record.args)
        return True
