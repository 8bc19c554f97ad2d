"""The sources the operator configured (VOXLIGHT_DICOMWEB_SOURCES, VOXLIGHT_DICOMWEB_SOURCES_FILE):
name -> base URL + how to authenticate, checked at start-up; the names a request may use (source
names, UIDs) and the volume id of a series."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

SOURCE_PATTERN = r"^[A-Za-z0-9_-]{1,32}$"
UID_PATTERN = r"^[0-9]+(\.[0-9]+)*$"
UID_MAX = 64
AUTH_MODES = ("none", "basic", "bearer", "passthrough")
PACS_AUTH_HEADER = "X-PACS-Authorization"
PACS_AUTH_QUERY = "pacs_auth"


class SourceConfigError(ValueError):
    """The operator's source configuration is wrong (raised at start-up)."""


@dataclass(frozen=True)
class Source:
    name: str
    url: str
    auth: str = "none"
    basic: tuple[str, str] | None = field(default=None, repr=False)
    token: str | None = field(default=None, repr=False)

    @property
    def passthrough(self) -> bool:
        return self.auth == "passthrough"

    def headers(self, credential: str | None) -> dict[str, str]:
        """The Authorization header of a request to this PACS."""
        if self.auth == "basic":
            user, pw = self.basic
            return {"Authorization": "Basic " + base64.b64encode(f"{user}:{pw}".encode()).decode()}
        if self.auth == "bearer":
            return {"Authorization": f"Bearer {self.token}"}
        if self.auth == "passthrough" and credential:
            return {"Authorization": credential}
        return {}

    def describe(self) -> dict:
        return {"name": self.name, "auth": self.auth}


def _env(cfg: dict, key: str, name: str) -> str:
    var = cfg.get(key)
    if not isinstance(var, str) or not var:
        raise SourceConfigError(f"DICOMweb source {name!r}: auth {cfg.get('auth')!r} needs {key!r}, "
                                f"the name of an environment variable")
    value = os.environ.get(var)
    if not value:
        raise SourceConfigError(f"DICOMweb source {name!r}: environment variable {var} ({key}) is not set")
    return value


def parse_source(name: str, cfg) -> Source:
    if not re.match(SOURCE_PATTERN, name):
        raise SourceConfigError(f"DICOMweb source name {name!r}: use 1-32 letters, digits, '-' or '_'")
    if isinstance(cfg, str):
        cfg = {"url": cfg}
    if not isinstance(cfg, dict):
        raise SourceConfigError(f"DICOMweb source {name!r}: expected an object with 'url' and 'auth'")
    unknown = set(cfg) - {"url", "auth", "user_env", "password_env", "token_env"}
    if unknown:
        raise SourceConfigError(f"DICOMweb source {name!r}: unknown keys {sorted(unknown)}")
    url = cfg.get("url")
    parts = urlsplit(url) if isinstance(url, str) else None
    if parts is None or parts.scheme not in ("http", "https") or not parts.hostname:
        raise SourceConfigError(f"DICOMweb source {name!r}: 'url' must be an http(s) URL, got {url!r}")
    if parts.username or parts.password or parts.query or parts.fragment:
        raise SourceConfigError(f"DICOMweb source {name!r}: the URL must not hold credentials, a query "
                                f"or a fragment (credentials come from the environment: see 'auth')")
    auth = cfg.get("auth", "none")
    if auth not in AUTH_MODES:
        raise SourceConfigError(f"DICOMweb source {name!r}: auth must be one of {list(AUTH_MODES)}, got {auth!r}")
    basic = (_env(cfg, "user_env", name), _env(cfg, "password_env", name)) if auth == "basic" else None
    token = _env(cfg, "token_env", name) if auth == "bearer" else None
    return Source(name, url.rstrip("/"), auth, basic, token)


def load_sources(inline: str | None, path: Path | None) -> dict[str, Source]:
    """Sources from the JSON text of VOXLIGHT_DICOMWEB_SOURCES and the file VOXLIGHT_DICOMWEB_SOURCES_FILE."""
    merged: dict[str, Source] = {}
    for what, text in (("VOXLIGHT_DICOMWEB_SOURCES", inline),
                       ("VOXLIGHT_DICOMWEB_SOURCES_FILE", _read(path) if path else None)):
        if not text:
            continue
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SourceConfigError(f"{what}: not valid JSON ({exc})") from None
        if not isinstance(obj, dict):
            raise SourceConfigError(f"{what}: expected a JSON object of name -> source")
        for name, cfg in obj.items():
            if name in merged:
                raise SourceConfigError(f"DICOMweb source {name!r} is defined twice")
            merged[name] = parse_source(name, cfg)
    return merged


def _read(path: Path) -> str:
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise SourceConfigError(f"VOXLIGHT_DICOMWEB_SOURCES_FILE: cannot read it ({exc.strerror})") from None


def volume_id(source: str, study: str, series: str) -> str:
    """The same series from the same source is the same volume, for every viewer and replica."""
    return "dw-" + hashlib.sha256(f"{source}\n{study}\n{series}".encode()).hexdigest()[:40]


_UID_RE = re.compile(UID_PATTERN)


def valid_uid(uid) -> bool:
    """A DICOM UID (digits and dots, at most 64 characters): the only thing voxlight puts in a PACS path."""
    return isinstance(uid, str) and len(uid) <= UID_MAX and bool(_UID_RE.match(uid))
