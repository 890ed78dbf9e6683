"""Fuzzing the inputs that come from outside: configuration files and Zenoh command payloads.

(The frame parser's fuzzing over random and mutated byte streams is in test_protocol.py.)
Bounded example counts keep CI short; the examples are the same on every run (conftest.py).
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from myarm_hil.app.service import COMMANDS
from myarm_hil.config import load_robot, load_scene, load_supervisor
from myarm_hil.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"
FILES = {
    "robot": (CONFIG / "robot-report.toml", load_robot),
    "scene": (CONFIG / "scene.toml", load_scene),
    "supervisor": (CONFIG / "supervisor.toml", load_supervisor),
}


def to_toml(data: dict[str, Any]) -> str:
    """A minimal TOML writer for what the fuzzer makes: tables of scalars, arrays and tables."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return str(v)
        if isinstance(v, float):
            if math.isnan(v):
                return "nan"
            if math.isinf(v):
                return "inf" if v > 0 else "-inf"
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{json.dumps(k)} = {value(x)}" for k, x in v.items()) + "}"
        raise TypeError(v)

    lines: list[str] = []

    def table(prefix: str, d: dict[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if prefix:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{json.dumps(k)} = {value(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{prefix}.{json.dumps(k)}" if prefix else json.dumps(k), v)

    table("", data)
    return "\n".join(lines) + "\n"


def leaf_paths(d: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out: list[tuple[str, ...]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            out.extend(leaf_paths(v, (*prefix, k)))
        else:
            out.append((*prefix, k))
    return out


WEIRD = st.one_of(
    st.none(),  # removes the key
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=9),
    st.lists(st.integers(min_value=-1000, max_value=1000), max_size=9),
    st.lists(st.text(max_size=3), max_size=4),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


@pytest.mark.parametrize("which", sorted(FILES))
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_mangled_config_is_one_clear_error_naming_the_key(
    which: str, data: st.DataObject, tmp_path: Path
) -> None:
    path, load = FILES[which]
    original = tomllib.loads(path.read_text(encoding="utf-8"))
    doc = json.loads(json.dumps(original))  # a deep copy
    paths = leaf_paths(doc)
    changed = data.draw(st.lists(st.sampled_from(paths), min_size=1, max_size=3, unique=True), label="keys")
    for key_path in changed:
        node = doc
        for k in key_path[:-1]:
            node = node[k]
        new = data.draw(WEIRD, label=".".join(key_path))
        if new is None:
            del node[key_path[-1]]
        else:
            node[key_path[-1]] = new
    if data.draw(st.booleans(), label="add an unknown key"):
        doc["no_such_key"] = 1
    target = tmp_path / f"{which}.toml"
    target.write_text(to_toml(doc), encoding="utf-8")
    try:
        load(target)
    except ConfigError as exc:
        text = str(exc)
        # One clear error: the file, the key (one of those changed, or its table), what is allowed.
        assert str(target) in text
        assert exc.key and exc.allowed
        touched = {k for p in changed for k in p} | {"no_such_key"}
        assert any(k in exc.key for k in touched) or exc.key in ("<file>", "<syntax>"), (exc.key, changed)
    # Anything else (KeyError, TypeError, ValueError, ...) fails the test: never a traceback.


def test_the_cli_reports_a_bad_config_without_a_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "supervisor.toml"
    bad.write_text('[loop]\nrate_hz = "fast"\n', encoding="utf-8")
    res = subprocess.run(
        [sys.executable, "-m", "myarm_hil.cli", "run", "--config", str(bad), "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert "loop.rate_hz" in res.stderr and "fast" in res.stderr
    assert json.loads(res.stdout.strip().splitlines()[-1])["result"] == "error"


@pytest.fixture(scope="module")
def served() -> Any:
    pytest.importorskip("zenoh")
    from test_service import finish, start_serve

    proc, endpoint = start_serve("--fast")
    try:
        yield proc, endpoint
    finally:
        finish(proc)


PAYLOADS = st.one_of(
    st.binary(max_size=64),
    st.text(max_size=40).map(lambda s: s.encode("utf-8", "replace")),
    st.recursive(
        st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False), st.text(max_size=8)),
        lambda inner: st.one_of(
            st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)
        ),
        max_leaves=8,
    ).map(lambda v: json.dumps(v).encode()),
)
NAMES = st.one_of(
    st.sampled_from(["status", "pause", "resume", "gripper", "reset", "stop", "nope", "start_", "STATUS"]),
    st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=10),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=NAMES, payload=PAYLOADS)
def test_random_command_payloads_always_get_one_well_formed_reply(
    served: Any, name: str, payload: bytes
) -> None:
    import zenoh

    from myarm_hil.app.telemetry import zenoh_config

    proc, endpoint = served
    session = _session(endpoint, zenoh, zenoh_config)
    replies = list(session.get(f"myarm/r7/cmd/{name}", payload=payload, timeout=5.0))
    assert len(replies) == 1
    r = replies[0]
    body = json.loads((r.ok if r.ok is not None else r.err).payload.to_string())
    try:
        parsed = json.loads(payload.decode("utf-8"))
        is_object = isinstance(parsed, dict) or not payload.strip()
    except (ValueError, UnicodeDecodeError):
        is_object = not payload.strip()
    if r.ok is not None:
        assert body["ok"] is True and is_object and name in COMMANDS
    else:
        assert body["ok"] is False and body["error"] and body["message"]
        if not is_object:
            assert body["error"] in ("bad_payload", "unknown_command")
    assert proc.poll() is None  # still serving


_SESSIONS: dict[str, Any] = {}


def _session(endpoint: str, zenoh: Any, zenoh_config: Any) -> Any:
    # One client session for all examples (opening one per example would dominate the time).
    if endpoint not in _SESSIONS:
        _SESSIONS[endpoint] = zenoh.open(zenoh_config(listen=[], connect=[endpoint]))
    return _SESSIONS[endpoint]


def test_serve_still_works_after_the_fuzz(served: Any) -> None:
    import zenoh

    from myarm_hil.app.telemetry import zenoh_config

    proc, endpoint = served
    session = _session(endpoint, zenoh, zenoh_config)
    replies = list(session.get("myarm/r7/cmd/status", payload="{}", timeout=5.0))
    assert json.loads(replies[0].ok.payload.to_string())["ok"] is True
    for s in _SESSIONS.values():
        s.close()
    _SESSIONS.clear()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
