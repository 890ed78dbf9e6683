"""``--rerun SPEC`` (run, serve, monitor): what it may be, and everything about it that can be
checked before a run moves the arm.

``save:PATH.rrd``, ``spawn`` (native viewer), ``connect[:URL]`` (a running viewer, default
``rerun+http://127.0.0.1:9876/proxy``) or ``serve`` (a gRPC server plus the web viewer).
rerun-sdk is imported only when asked for (``pip install 'myarm-hil[viz]'``).
"""

from __future__ import annotations

import os
import socket
import sys
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from myarm_hil.errors import ConfigError

SPECS = "save:PATH.rrd, spawn, connect[:URL] or serve"
DEFAULT_VIEWER = "rerun+http://127.0.0.1:9876/proxy"
RERUN_VERSION = "0.41.0"


def rerun_module() -> Any:
    """``import rerun``, or one ConfigError that names the extra to install."""
    try:
        import rerun
    except ImportError:
        raise ConfigError(
            "--rerun",
            "rerun-sdk",
            "not installed",
            f"install the viewer extra: pip install 'myarm-hil[viz]' (rerun-sdk=={RERUN_VERSION})",
        ) from None
    return rerun


@dataclass(frozen=True)
class RerunSpec:
    """A parsed ``--rerun`` value."""

    kind: str  # save | spawn | connect | serve
    arg: str | None = None


def parse_spec(spec: str) -> RerunSpec:
    kind, sep, arg = spec.partition(":")
    if kind == "save" and sep and arg:
        return RerunSpec("save", arg)
    if kind in ("spawn", "serve") and not sep:
        return RerunSpec(kind)
    if kind == "connect":
        return RerunSpec("connect", arg or None)
    raise ConfigError("--rerun", "spec", spec, f"must be one of {SPECS}")


def check_spec(spec: str) -> RerunSpec:
    """Everything about ``spec`` that can be known before a run: its form, rerun-sdk installed,
    a ``save:`` folder that exists, a display for ``spawn``, a viewer listening for ``connect``.
    A run is refused before it plans, not after it has moved, with one ConfigError."""
    s = parse_spec(spec)
    rerun_module()
    if s.kind == "save":
        assert s.arg is not None
        folder = Path(s.arg).resolve().parent
        if not folder.is_dir():
            raise ConfigError(
                "--rerun", "save", s.arg, f"the folder {folder} does not exist: create it first"
            )
        if not os.access(folder, os.W_OK):
            raise ConfigError("--rerun", "save", s.arg, f"the folder {folder} is not writable")
    elif s.kind == "spawn" and sys.platform.startswith("linux"):
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise ConfigError(
                "--rerun",
                "spawn",
                "no display",
                "a native viewer needs a display (DISPLAY is not set): use save:PATH.rrd, serve, "
                "or connect to a viewer on another machine",
            )
    elif s.kind == "connect":
        _probe_viewer(s.arg or DEFAULT_VIEWER)
    return s


# An HTTP/2 client's opening (RFC 9113 §3.4): the preface, then an empty SETTINGS frame.
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
_PROBE_TIMEOUT_S = 2.0


def _probe_viewer(url: str) -> None:
    # rerun-sdk's gRPC sink blocks without end (deaf to Ctrl-C) when nothing, or something that
    # is not a gRPC server, is at the URL: ask the port for HTTP/2's SETTINGS before a run starts.
    parts = urllib.parse.urlsplit(url.removeprefix("rerun+"))
    host, port = parts.hostname, parts.port
    if not host or port is None or parts.scheme not in ("http", "https", "rerun"):
        raise ConfigError("--rerun", "connect", url, "must look like rerun+http://HOST:PORT/proxy")

    def refuse(why: str) -> ConfigError:
        return ConfigError(
            "--rerun",
            "connect",
            url,
            f"no Rerun viewer answers there ({why}): start `rerun`, or use save:PATH.rrd",
        )

    try:
        with socket.create_connection((host, port), timeout=_PROBE_TIMEOUT_S) as sock:
            if parts.scheme == "https":
                return  # TLS: the port is open; the handshake is the SDK's
            sock.sendall(_H2_PREFACE)
            head = b""
            while len(head) < 9:
                chunk = sock.recv(9 - len(head))
                if not chunk:
                    raise refuse("it closed the connection")
                head += chunk
    except TimeoutError:
        raise refuse(f"no HTTP/2 answer within {_PROBE_TIMEOUT_S:g} s") from None
    except OSError as exc:
        raise refuse(exc.strerror or str(exc)) from None
    if head[3] != 4:  # a server's first frame is its SETTINGS
        raise refuse("it does not speak gRPC")
