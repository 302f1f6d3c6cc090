"""The import graph of rc-hil's own modules keeps its layers (docs/architecture.md, "Packages").

Bottom to top:

(a) the wire contract: ``protocols.{keys,frames,units,linudp,timing}`` and the ``protocols`` package
    itself; only the standard library, numpy, msgspec and each other;
(b) the transport and node runtime: the rest of ``protocols``; no plant or service, no rich or rerun,
    typer only in ``protocols.cli_options``, cryptography only in ``protocols.security_files``;
(c) the emulator (``plant_emulator``) and each service (``services.<name>``) over (a), (b) and the
    shared library ``services.drive``: never another service, and nothing in ``plant_emulator`` imports
    ``services``. A service reads the bench description (``plant_emulator.config``) only on use or for
    type hints;
(d) on top: ``services.launcher``, ``services.experiments`` and the top-level commands
    (``services/cli.py``, ``operator_cli.py``, ``router_cli.py``, ``security_cli.py``).

Also: the numerics and the in-process runner never reach zenoh, and what a node process loads (a node,
the bus, the session) reaches neither cryptography nor typer. The graph is read from the source
(``ast``), so a test here names every offending import with its file and line; the checker is itself
checked on made-up sources that break each rule.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocols", "plant_emulator", "services")

CONTRACT = frozenset(
    {
        "protocols",
        "protocols.keys",
        "protocols.frames",
        "protocols.units",
        "protocols.linudp",
        "protocols.timing",
    }
)
CONTRACT_THIRD_PARTY = frozenset({"numpy", "msgspec"})
RUNTIME_FORBIDDEN = {"rich": None, "rerun": None, "typer": "protocols.cli_options"}
"""Third-party packages the runtime may not import, and the one runtime module that may (or none)."""
CRYPTO_MODULE = "protocols.security_files"
SHARED = frozenset({"services", "services.drive"})
"""Packages every service may import: the ``services`` package itself and the drive library."""
TOP = frozenset(
    {
        "services.launcher",
        "services.experiments",
        "services.cli",
        "services.operator_cli",
        "services.router_cli",
        "services.security_cli",
    }
)
BENCH_DESCRIPTION = "plant_emulator.config"

NUMERICS = (
    "services.rc_trajectory.bspline",
    "services.rc_trajectory.repetitive",
    "services.rc_trajectory.viapoints",
    "services.rc_trajectory.streamer",
    "services.controller.core",
    "services.controller.position_stream",
    "services.disturbance.core",
    "services.drive.sequencer",
    "services.drive.velocity",
)
NODE_PROCESS = (
    "protocols.bus",
    "protocols.zenoh_bus",
    "protocols.session",
    "protocols.node",
    "protocols.router",
    "plant_emulator.node",
    "services.bridge.node",
    "services.controller.node",
    "services.disturbance.node",
    "services.monitor.node",
    "services.rc_trajectory.node",
)


@dataclass(frozen=True)
class Import:
    """One imported module, as the importing file's source says (``target`` absolute, dotted)."""

    module: str
    target: str
    path: str
    line: int
    lazy: bool
    """Inside a function: loaded on use, not when ``module`` is imported."""
    typing_only: bool
    """Under ``if TYPE_CHECKING:``: never loaded at run time."""

    def where(self) -> str:
        return f"{self.path}:{self.line}: {self.module} imports {self.target}"


def module_name(path: str) -> str:
    """``services/drive/errors.py`` -> ``services.drive.errors``; a package's ``__init__.py`` -> it."""
    parts = list(Path(path).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def parse_imports(path: str, source: str, modules: frozenset[str]) -> list[Import]:
    """Every import in ``source``; ``from X import Y`` counts ``X.Y`` too when that is one of ``modules``."""
    module = module_name(path)
    package = module if Path(path).name == "__init__.py" else module.rpartition(".")[0]
    found: list[Import] = []

    def visit(node: ast.AST, lazy: bool, typing_only: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                visit(child, True, typing_only)
                continue
            if isinstance(child, ast.If) and _is_type_checking(child.test):
                for statement in child.body:
                    visit(ast.Module(body=[statement], type_ignores=[]), lazy, True)
                for statement in child.orelse:
                    visit(ast.Module(body=[statement], type_ignores=[]), lazy, typing_only)
                continue
            targets: list[str] = []
            if isinstance(child, ast.Import):
                targets = [alias.name for alias in child.names]
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = package.split(".")[: len(package.split(".")) - (child.level - 1)]
                    origin = ".".join([*base, *([child.module] if child.module else [])])
                else:
                    origin = child.module or ""
                targets = [origin]
                targets += [f"{origin}.{a.name}" for a in child.names if f"{origin}.{a.name}" in modules]
            for target in targets:
                found.append(Import(module, target, path, child.lineno, lazy, typing_only))
            visit(child, lazy, typing_only)

    visit(ast.parse(source, filename=path), False, False)
    return found


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def _component(name: str) -> str:
    """The layer-(c) unit a module belongs to: ``plant_emulator`` or ``services.<name>``."""
    parts = name.split(".")
    return ".".join(parts[:2]) if parts[0] == "services" else parts[0]


def layer(name: str) -> str:
    """``contract``, ``runtime``, ``shared``, ``component`` or ``top`` (only for the repo's modules)."""
    if name in CONTRACT:
        return "contract"
    if _within(name, "protocols"):
        return "runtime"
    if any(_within(name, top) for top in TOP):
        return "top"
    if name in SHARED or any(_within(name, p) for p in SHARED if p != "services"):
        return "shared"
    return "component"


def _third_party(target: str) -> str | None:
    top = target.partition(".")[0]
    if top in PACKAGES or top in sys.stdlib_module_names:
        return None
    return top


def violations(imports: Iterable[Import]) -> list[str]:
    """Every import that breaks a layer rule, as ``path:line: module imports target (why)``."""
    found: list[str] = []
    for imp in imports:
        source_layer = layer(imp.module)
        external = _third_party(imp.target)
        repo = imp.target.partition(".")[0] in PACKAGES
        target_layer = layer(imp.target) if repo else None
        why = None
        if source_layer == "contract":
            if external is not None and external not in CONTRACT_THIRD_PARTY:
                why = "the wire contract imports only the stdlib, numpy and msgspec"
            elif repo and target_layer != "contract":
                why = "the wire contract imports only the wire contract"
        elif source_layer == "runtime":
            if repo and not _within(imp.target, "protocols"):
                why = "the runtime imports no emulator or service"
            elif external in RUNTIME_FORBIDDEN and RUNTIME_FORBIDDEN[external] != imp.module:
                allowed = RUNTIME_FORBIDDEN[external]
                why = f"{external} only in {allowed}" if allowed else f"the runtime imports no {external}"
            elif external == "cryptography" and imp.module != CRYPTO_MODULE:
                why = f"cryptography only in {CRYPTO_MODULE} (the certificates)"
        elif source_layer in ("shared", "component") and repo and target_layer in ("component", "top"):
            own = source_layer == "component" and _component(imp.target) == _component(imp.module)
            bench = imp.target == BENCH_DESCRIPTION and (imp.lazy or imp.typing_only)
            if _within(imp.module, "plant_emulator") and _within(imp.target, "services"):
                why = "plant_emulator imports no service"
            elif target_layer == "top":
                why = "only the launcher, experiments and top-level commands are on top"
            elif not own and not (bench and _within(imp.module, "services")):
                why = (
                    "a service imports no other service (shared code goes to services.drive)"
                    if imp.target != BENCH_DESCRIPTION
                    else "a service reads the bench description only on use or for type hints"
                )
        if why is not None:
            found.append(f"{imp.where()} ({why})")
    return found


def _repo_sources() -> dict[str, str]:
    return {
        str(path.relative_to(ROOT)): path.read_text(encoding="utf-8")
        for package in PACKAGES
        for path in sorted((ROOT / package).rglob("*.py"))
    }


def graph(sources: Mapping[str, str]) -> tuple[frozenset[str], list[Import]]:
    """The repo's module names and all their imports."""
    modules = frozenset(module_name(path) for path in sources)
    imports = [imp for path, text in sources.items() for imp in parse_imports(path, text, modules)]
    return modules, imports


def _with_parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


def loaded_by(start: Iterable[str], modules: frozenset[str], imports: list[Import]) -> dict[str, str]:
    """What importing ``start`` loads at run time (lazy and type-only imports aside): each module or
    third-party top-level name, with the first chain ``a -> b -> c`` that reaches it."""
    edges: dict[str, list[str]] = {}
    for imp in imports:
        if not imp.lazy and not imp.typing_only:
            edges.setdefault(imp.module, []).append(imp.target)
    reached: dict[str, str] = {}
    todo = [(name, name) for name in start]
    while todo:
        name, chain = todo.pop()
        for part in _with_parents(name) if name.partition(".")[0] in PACKAGES else [name.partition(".")[0]]:
            if part in reached:
                continue
            reached[part] = chain if part == name else f"{chain} (package {part})"
            if part in modules:
                todo += [(target, f"{reached[part]} -> {target}") for target in edges.get(part, [])]
    return reached


# --- the repository -------------------------------------------------------------------------------------

SOURCES = _repo_sources()
MODULES, IMPORTS = graph(SOURCES)


def test_every_import_keeps_its_layer() -> None:
    found = violations(IMPORTS)
    assert not found, "imports against the layers:\n" + "\n".join(found)


def test_nothing_below_the_services_imports_them() -> None:
    found = [
        imp.where()
        for imp in IMPORTS
        if _within(imp.target, "services")
        and (_within(imp.module, "protocols") or _within(imp.module, "plant_emulator"))
    ]
    assert not found, "\n".join(found)


def test_the_numerics_never_reach_zenoh() -> None:
    found = {name: chain for name in NUMERICS if "zenoh" in (chain := loaded_by([name], MODULES, IMPORTS))}
    assert not found, "\n".join(f"{name}: {chain['zenoh']}" for name, chain in found.items())


def test_the_frequency_response_measurement_reaches_no_zenoh_by_its_own_imports() -> None:
    # Its package (services.experiments) loads the launcher; what the measurement itself imports must not.
    own = [imp.target for imp in IMPORTS if imp.module == "services.experiments.frequency_response"]
    assert own
    reached = loaded_by(own, MODULES, IMPORTS)
    assert "zenoh" not in reached, reached.get("zenoh")


def test_the_in_process_runner_never_loads_zenoh() -> None:
    # `--transport inproc` runs the whole loop in one process: its endpoint check is a pure module.
    reached = loaded_by(["services.launcher.inproc"], MODULES, IMPORTS)
    assert "zenoh" not in reached, reached.get("zenoh")


def test_a_node_process_loads_neither_cryptography_nor_typer() -> None:
    found = [
        f"{name}: {reached[heavy]}"
        for name in NODE_PROCESS
        for reached in [loaded_by([name], MODULES, IMPORTS)]
        for heavy in ("cryptography", "typer", "rich", "rerun")
        if heavy in reached and not (heavy == "rerun" and name == "services.monitor.node")
    ]
    assert not found, "\n".join(found)


def test_only_the_certificate_command_loads_cryptography() -> None:
    loaders = sorted(m for m in MODULES if "cryptography" in loaded_by([m], MODULES, IMPORTS))
    assert CRYPTO_MODULE in loaders
    allowed = {CRYPTO_MODULE, "protocols.security_link", "services.security_cli"}
    assert set(loaders) <= allowed, sorted(set(loaders) - allowed)


def test_the_drive_service_clis_load_no_emulator() -> None:
    for cli in ("services.controller.cli", "services.disturbance.cli"):
        reached = loaded_by([cli], MODULES, IMPORTS)
        assert not [name for name in reached if _within(name, "plant_emulator")], cli


def test_every_module_has_a_layer() -> None:
    assert {layer(m) for m in MODULES} == {"contract", "runtime", "shared", "component", "top"}
    assert all(m in MODULES for m in (*CONTRACT, *NUMERICS, *NODE_PROCESS, CRYPTO_MODULE))


# --- the checker, on sources that break each rule -------------------------------------------------------

BROKEN = {
    "protocols/frames.py": "import json\nimport zenoh\nfrom protocols.bus import Bus\n",
    "protocols/linudp.py": "from .frames import ControlWord\nfrom . import units\nimport typer\n",
    "protocols/session.py": "import typer\nfrom cryptography import x509\nimport services.drive.errors\n",
    "plant_emulator/linudp_face.py": "from services.bridge.linudp import Request\n",
    "services/disturbance/core.py": (
        "from services.controller.core import ControllerError\n"
        "from services.drive.velocity import VelocityEstimator\n"
        "from services.disturbance import settings\n"
    ),
    "services/controller/cli.py": (
        "from typing import TYPE_CHECKING\n"
        "from plant_emulator.config import ConfigError\n"
        "if TYPE_CHECKING:\n"
        "    from plant_emulator.config import EmulatorConfig\n"
        "def bench():\n"
        "    from plant_emulator.config import load_config\n"
    ),
    "services/drive/feedback.py": "from services.launcher.run_config import RunConfig\n",
    "services/launcher/inproc.py": "from services.controller.core import PositionController\nimport rich\n",
}


def test_the_checker_names_each_broken_rule_with_file_and_line() -> None:
    modules = MODULES | {module_name(path) for path in BROKEN}
    imports = [imp for path, text in BROKEN.items() for imp in parse_imports(path, text, modules)]
    found = violations(imports)
    expected = [
        "protocols/frames.py:2: protocols.frames imports zenoh (the wire contract imports only",
        "protocols/frames.py:3: protocols.frames imports protocols.bus (the wire contract imports only the",
        "protocols/linudp.py:3: protocols.linudp imports typer",
        "protocols/session.py:1: protocols.session imports typer (typer only in protocols.cli_options)",
        "protocols/session.py:2: protocols.session imports cryptography (cryptography only in",
        "protocols/session.py:3: protocols.session imports services.drive.errors (the runtime imports no",
        "plant_emulator/linudp_face.py:1: plant_emulator.linudp_face imports services.bridge.linudp "
        "(plant_emulator imports no service)",
        "services/disturbance/core.py:1: services.disturbance.core imports services.controller.core "
        "(a service imports no other service",
        "services/controller/cli.py:2: services.controller.cli imports plant_emulator.config (a service "
        "reads the bench description only on use or for type hints)",
        "services/drive/feedback.py:1: services.drive.feedback imports services.launcher.run_config",
    ]
    for start in expected:
        assert [f for f in found if f.startswith(start)], f"not reported: {start}\n" + "\n".join(found)
    assert len(found) == len(expected), "\n".join(found)  # json, relative contract imports, drive, own
    # package, the lazy and type-only bench reads, and anything in the top layer are fine


def test_relative_and_from_package_imports_resolve() -> None:
    modules = MODULES
    [a, b, c] = parse_imports(
        "plant_emulator/node.py", "from .config import X\nfrom protocols import security_link\n", modules
    )
    assert (a.target, a.line) == ("plant_emulator.config", 1)
    assert (b.target, c.target) == ("protocols", "protocols.security_link")
    lazy = parse_imports("services/x.py", "def f():\n    import zenoh\n", modules)
    assert lazy[0].lazy and not lazy[0].typing_only


def test_loaded_by_follows_packages_and_chains() -> None:
    sources = {
        "services/__init__.py": "",
        "services/a/__init__.py": "import services.a.b\n",
        "services/a/b.py": "import zenoh\n",
        "services/c.py": "from services.a import nothing\ndef later():\n    import rerun\n",
    }
    modules, imports = graph(sources)
    reached = loaded_by(["services.c"], modules, imports)
    assert "zenoh" in reached and "rerun" not in reached
    assert reached["zenoh"].startswith("services.c -> services.a")
