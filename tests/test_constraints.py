"""constraints.txt: every dependency pinned within pyproject.toml's ranges, used by every install.

A fresh machine (CI, a user's, the image) must install the versions the suite passed with:
a dependency added to pyproject.toml without `make lock`, a pin outside its range, or an
install that ignores the file would let the registry of the day decide.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parent.parent
CONSTRAINTS = ROOT / "constraints.txt"


def pins() -> dict[str, Version]:
    """Package name (canonical) -> pinned version, from ``name==version`` lines."""
    out: dict[str, Version] = {}
    for line in CONSTRAINTS.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        assert sep and version, f"constraints.txt: {line!r} is not name==version"
        key = canonicalize_name(name)
        assert key not in out, f"constraints.txt pins {name} twice"
        out[key] = Version(version)
    return out


def project_requirements() -> list[Requirement]:
    """pyproject.toml's dependencies and every extra's (the project's own extras left out)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in project.get("optional-dependencies", {}).values():
        reqs += [Requirement(r) for r in extra]
    own = canonicalize_name(project["name"])
    return [r for r in reqs if canonicalize_name(r.name) != own]


def test_constraints_pin_every_requirement_within_its_range() -> None:
    pinned = pins()
    reqs = project_requirements()
    assert len(reqs) > 20, "pyproject.toml's requirements were not found"
    for req in reqs:
        if req.marker is not None and not req.marker.evaluate():
            continue
        key = canonicalize_name(req.name)
        assert key in pinned, f"{req.name} is not in constraints.txt: run `make lock`"
        assert req.specifier.contains(pinned[key], prereleases=True), (
            f"constraints.txt pins {req.name}=={pinned[key]}, outside pyproject.toml's "
            f"{req.specifier}: run `make lock`")


def test_constraints_do_not_pin_the_project_itself() -> None:
    assert "lidarseg" not in pins()


@pytest.mark.parametrize("target", [".venv/.installed", ".venv/.installed-test"])
def test_the_makefile_installs_with_the_constraints(target: str) -> None:
    text = (ROOT / "Makefile").read_text()
    assert re.search(r"^CONSTRAINTS\s*:=\s*constraints\.txt$", text, re.MULTILINE)
    rule = re.search(rf"^\$\(VENV\)/{re.escape(Path(target).name)}:(.*)\n\t(.*)$",
                     text, re.MULTILINE)
    assert rule, f"no rule for {target}"
    prerequisites, recipe = rule.groups()
    # A changed constraints file reinstalls.
    assert "$(CONSTRAINTS)" in prerequisites, prerequisites
    assert "$(PIP) install" in recipe and "-c $(CONSTRAINTS)" in recipe, recipe


def test_the_image_installs_its_dependencies_with_the_constraints() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^COPY [^\n]*\bconstraints\.txt\b", text, re.MULTILINE)
    # Every pip install that resolves dependencies (not --no-deps) is constrained.
    installs = re.findall(r"pip install ([^&\\\n]*)", text)
    resolving = [a for a in installs if "--no-deps" not in a and "--upgrade pip" not in a]
    assert resolving, installs
    for args in resolving:
        assert "-c constraints.txt" in args, args
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert "constraints.txt" not in ignored
