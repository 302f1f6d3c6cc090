"""Reading ``requirements.lock``, the pip constraints file that pins rc-hil's whole dependency set.

Used by ``tests/test_lock.py`` and ``tests/test_compose.py`` (the router image's release is the locked
``eclipse-zenoh``).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import NormalizedName, canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"
PYPROJECT = ROOT / "pyproject.toml"


def lock_requirements(path: Path = LOCK) -> list[Requirement]:
    """Every requirement line of the lock (comments and ``# via`` annotations dropped), markers kept."""
    lines = (line.split("#", 1)[0].strip() for line in path.read_text().splitlines())
    return [Requirement(line) for line in lines if line]


def pinned_version(requirement: Requirement) -> str | None:
    """The version of an exact ``==X`` pin (no wildcard, no other clause), else ``None``."""
    specifiers = list(requirement.specifier)
    if len(specifiers) != 1 or specifiers[0].operator != "==" or "*" in specifiers[0].version:
        return None
    return specifiers[0].version


def locked_versions(path: Path = LOCK) -> dict[NormalizedName, str]:
    """Package name -> pinned version for this interpreter and platform (the lines whose marker holds)."""
    pins: dict[NormalizedName, str] = {}
    for requirement in lock_requirements(path):
        if requirement.marker is not None and not requirement.marker.evaluate():
            continue
        version = pinned_version(requirement)
        if version is None:
            raise ValueError(f"{path.name}: {requirement} is not an exact '==' pin")
        name = canonicalize_name(requirement.name)
        if name in pins:
            raise ValueError(f"{path.name}: {name} is pinned twice for this environment")
        pins[name] = version
    return pins


def project_requirements(path: Path = PYPROJECT) -> dict[str, list[Requirement]]:
    """pyproject's requirements by group: ``""`` for the runtime dependencies, then one per extra."""
    project = tomllib.loads(path.read_text())["project"]
    groups = {"": project["dependencies"], **project.get("optional-dependencies", {})}
    return {name: [Requirement(text) for text in texts] for name, texts in groups.items()}
