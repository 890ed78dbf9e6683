"""The import rules: which part of the package may import which (docs/design.md, "Layers").

Read from the source with ``ast`` (imports inside functions included), so a new arrow that breaks
the layering fails here, in CI, rather than drifting in unnoticed.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "myarm_hil"

# Each layer and what it may import besides itself (and the standard library / third parties).
BOTTOM = ("errors", "task", "kinematics")
ALLOWED: dict[str, tuple[str, ...]] = {
    "errors": (),
    "task": (),
    "kinematics": ("errors",),
    "config": (*BOTTOM,),
    "backend": (*BOTTOM,),
    "driver": (*BOTTOM, "config", "backend"),
    # The emulators speak the arms' wire codecs (one codec for both ends) and read the CAN motor
    # table that describes the motors they emulate; nothing else of driver/.
    "sim_backend": (*BOTTOM, "config", "backend", "driver.protocol", "driver.damiao", "driver.can_config"),
    "rigs": (*BOTTOM, "config", "backend", "driver", "sim_backend"),
    "supervisor": (*BOTTOM, "config", "backend"),
    "app": (*BOTTOM, "config", "backend", "supervisor"),
    "cli": ("*",),
}


def _layer(module: str) -> str:
    parts = module.split(".")[1:]  # without "myarm_hil"
    if not parts or parts[0] == "__init__":
        return "cli"  # the package's own __init__ and __main__: entry points
    head = parts[0]
    if head.startswith("cli") or head in ("__main__", "api"):
        return "cli"
    return head


def _modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        name = ".".join(rel.parts)
        out.append((name.removesuffix(".__init__"), path))
    return out


def _is_module(name: str) -> bool:
    path = PACKAGE.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _imports(module: str, path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:  # `from pkg import module` imports pkg.module
                sub = f"{base}.{alias.name}"
                found.append((node.lineno, sub if _is_module(sub) else base))
    return [(line, name) for line, name in found if name == "myarm_hil" or name.startswith("myarm_hil.")]


def _allowed(layer: str, target: str) -> bool:
    rules = ALLOWED[layer]
    if "*" in rules:
        return True
    inner = target.split(".", 1)[1] if "." in target else ""
    if not inner or inner == "__version__" or _layer(target) == layer:
        return True
    return any(inner == rule or inner.startswith(rule + ".") for rule in rules)


def test_every_module_belongs_to_a_layer() -> None:
    unknown = {name for name, _ in _modules() if _layer(name) not in ALLOWED}
    assert not unknown, f"modules outside every layer (add them to ALLOWED): {sorted(unknown)}"


@pytest.mark.parametrize(("module", "path"), _modules(), ids=[m for m, _ in _modules()])
def test_imports_follow_the_layers(module: str, path: Path) -> None:
    layer = _layer(module)
    bad = [
        f"{path.name}:{line} imports {target}"
        for line, target in _imports(module, path)
        if not _allowed(layer, target)
    ]
    assert not bad, f"{module} ({layer}) may import only {ALLOWED[layer]}: " + "; ".join(bad)


def test_the_rules_catch_a_forbidden_arrow() -> None:
    # The four arrows this test was written against, and allowed ones beside them.
    assert not _allowed("config", "myarm_hil.driver.damiao")
    assert not _allowed("driver", "myarm_hil.sim_backend.dm_emulator")
    assert not _allowed("sim_backend", "myarm_hil.driver.backend")
    assert not _allowed("supervisor", "myarm_hil.sim_backend.kinematic")
    assert not _allowed("supervisor", "myarm_hil.app.telemetry")
    assert _allowed("sim_backend", "myarm_hil.driver.protocol")
    assert _allowed("rigs", "myarm_hil.sim_backend.emulator")
    assert _allowed("app", "myarm_hil.supervisor.records")


def test_the_design_document_names_every_module() -> None:
    design = (PACKAGE.parent / "docs" / "design.md").read_text(encoding="utf-8")
    unnamed = [
        str(path.relative_to(PACKAGE.parent))
        for _, path in _modules()
        if path.name != "__init__.py" and path.name not in design and f"{path.stem}.py" not in design
    ]
    assert not unnamed, f"docs/design.md does not name {unnamed}: add them to its module map"
