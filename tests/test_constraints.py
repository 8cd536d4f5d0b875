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


def build_requirements() -> list[Requirement]:
    """pyproject.toml's ``[build-system] requires`` (what compiles the kernels)."""
    build = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]
    return [Requirement(r) for r in build["requires"]]


def project_requirements() -> list[Requirement]:
    """pyproject.toml's dependencies and every extra's (the project's own extras left out)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in project.get("optional-dependencies", {}).values():
        reqs += [Requirement(r) for r in extra]
    own = canonicalize_name(project["name"])
    return [r for r in reqs if canonicalize_name(r.name) != own]


@pytest.mark.parametrize("which", ["project", "build"])
def test_constraints_pin_every_requirement_within_its_range(which: str) -> None:
    pinned = pins()
    reqs = project_requirements() if which == "project" else build_requirements()
    assert len(reqs) > (20 if which == "project" else 1), f"no {which} requirements found"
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
    # The isolated build that compiles the kernels gets the pinned setuptools and Cython too.
    assert "--build-constraint $(CONSTRAINTS)" in recipe, recipe
    # --build-constraint needs pip >= 25.3: the venv's pip is upgraded to at least that.
    venv = re.search(r"^\$\(VENV\)/bin/activate:.*\n((?:\t.*\n)+)", text, re.MULTILINE)
    assert venv and "install -q --upgrade 'pip>=25.3'" in venv.group(1), venv


def test_the_image_installs_its_dependencies_with_the_constraints() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^COPY [^\n]*\bconstraints\.txt\b", text, re.MULTILINE)
    # Every pip install that resolves dependencies (not --no-deps) is constrained.
    installs = re.findall(r"pip install ([^&\\\n]*)", text)
    resolving = [a for a in installs
                 if "--no-deps" not in a and not re.match(r"--upgrade '?pip\b", a)]
    assert resolving, installs
    for args in resolving:
        assert "-c constraints.txt" in args, args
    # Every install that builds the project compiles the kernels with the pinned build tools,
    # after the venv's pip was upgraded to one that knows --build-constraint.
    building = [a for a in installs if re.search(r"(^|\s)'?\.(\[\w+\])?'?(\s|$)", a)]
    assert len(building) == 2, installs
    for args in building:
        assert "--build-constraint constraints.txt" in args, args
    assert text.index("--upgrade 'pip>=25.3'") < text.index("--build-constraint constraints")
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert "constraints.txt" not in ignored
