"""One lock of the whole dependency set: ``requirements.lock`` pins what pyproject names, and is what runs.

The lock is a pip constraints file compiled from ``pyproject.toml`` with every extra (the command is in the
README). It must pin every package pyproject names, inside pyproject's range; this test environment must
be installed from it (every distribution rc-hil pulls in, at its pinned version); every documented
install (README, ``.ci/run``, ``Dockerfile``) must go through it; and what the benchmarks import must come
with an extra (``bench`` holds their profilers).
"""

from __future__ import annotations

import ast
import re
import sys
from importlib import metadata
from pathlib import Path

from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.utils import NormalizedName, canonicalize_name

from tests.lockfile import (
    LOCK,
    ROOT,
    lock_requirements,
    locked_versions,
    pinned_version,
    project_requirements,
)

PROJECT = "rc-hil"


def test_every_lock_line_is_an_exact_pin() -> None:
    loose = [str(r) for r in lock_requirements() if pinned_version(r) is None]
    assert loose == []
    assert locked_versions()  # and exactly one pin per package for this interpreter and platform


def test_the_lock_pins_every_package_pyproject_names_within_its_range() -> None:
    pins = locked_versions()
    groups = project_requirements()
    assert {"", "test", "bench"} <= set(groups)
    for group, requirements in groups.items():
        for requirement in requirements:
            name = canonicalize_name(requirement.name)
            assert name in pins, f"{requirement} ({group or 'runtime'}) is not in {LOCK.name}"
            assert requirement.specifier.contains(pins[name], prereleases=True), (requirement, pins[name])


def _marker_holds(marker: Marker | None, extras: set[str]) -> bool:
    if marker is None:
        return True
    return any(marker.evaluate({"extra": extra}) for extra in extras | {""})


def _installed_extras() -> set[str]:
    """The extras of rc-hil whose every requirement is installed (``test`` at least, to run this)."""
    installed = {canonicalize_name(d.metadata["Name"]) for d in metadata.distributions()}
    return {
        group
        for group, requirements in project_requirements().items()
        if group and all(canonicalize_name(r.name) in installed for r in requirements)
    }


def _dependency_closure(extras: set[str]) -> dict[NormalizedName, str]:
    """Installed name -> version of every distribution rc-hil (with ``extras``) depends on, transitively."""
    found: dict[NormalizedName, str] = {}
    todo = [Requirement(text) for text in metadata.requires(PROJECT) or []]
    todo = [r for r in todo if _marker_holds(r.marker, extras)]
    while todo:
        requirement = todo.pop()
        name = canonicalize_name(requirement.name)
        if name in found:
            continue
        distribution = metadata.distribution(name)
        found[name] = distribution.version
        for text in distribution.requires or []:
            nested = Requirement(text)
            if _marker_holds(nested.marker, set(requirement.extras)):
                todo.append(nested)
    return found


def test_this_environment_is_installed_from_the_lock() -> None:
    pins = locked_versions()
    extras = _installed_extras()
    assert "test" in extras
    closure = _dependency_closure(extras)
    assert {canonicalize_name(r.name) for r in project_requirements()[""]} <= set(closure)
    unlocked = sorted(set(closure) - set(pins))
    assert unlocked == [], f"installed for rc-hil but not in {LOCK.name}"
    wrong = {name: (version, pins[name]) for name, version in closure.items() if version != pins[name]}
    assert wrong == {}, "installed version, locked version"
    # Whatever else is installed and locked (an extra only partly installed) is at its pin too.
    for distribution in metadata.distributions():
        name = canonicalize_name(distribution.metadata["Name"])
        if name in pins and name != canonicalize_name(PROJECT):
            assert distribution.version == pins[name], name


def _readme_installs() -> list[str]:
    """The README's command lines that pip-install rc-hil itself (``-e .`` or ``-e '.[extras]'``)."""
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, flags=re.DOTALL)
    lines = [line.strip() for block in blocks for line in block.splitlines()]
    return [line for line in lines if re.search(r"pip install .*-e '?\.", line)]


def test_every_documented_install_goes_through_the_lock() -> None:
    commands = _readme_installs()
    assert len(commands) >= 3, commands  # the loop, the tests, the benchmarks
    for command in commands:
        assert f"-c {LOCK.name}" in command, command
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if "pip install" in line]
    assert len(ci) == 1 and ci[0] in commands, ".ci/run must run exactly the README's test command"
    assert "pytest" in ci[0]
    # The viewer the README names is the locked one.
    assert f"rerun-sdk {locked_versions()['rerun-sdk']}" in (ROOT / "README.md").read_text()
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert re.search(rf"^COPY .*\b{re.escape(LOCK.name)}\b", dockerfile, flags=re.MULTILINE)
    assert re.search(rf"pip install .*-c {re.escape(LOCK.name)} ", dockerfile)


def _imported_top_level_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.partition(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.partition(".")[0])
    return names


def test_every_module_a_benchmark_imports_comes_with_an_extra() -> None:
    # The benchmarks run after `pip install -c requirements.lock -e '.[test,bench]'` (README): each
    # third-party module they import is provided by a package pyproject names or one of its dependencies.
    local = {"benchmarks", "tests", "tools", "protocols", "plant_emulator", "services"}
    named = {canonicalize_name(r.name) for group in project_requirements().values() for r in group}
    providers = metadata.packages_distributions()
    pins = locked_versions()
    scripts = sorted((ROOT / "benchmarks").glob("*.py"))
    assert scripts
    for script in scripts:
        for module in sorted(_imported_top_level_modules(script) - local - set(sys.stdlib_module_names)):
            distributions = {canonicalize_name(d) for d in providers.get(module, [])}
            if distributions:  # installed: from a locked package
                assert distributions & set(pins), (script.name, module, distributions)
            else:  # not installed here (the bench extra): pyproject must name it
                assert canonicalize_name(module) in named, (script.name, module)
