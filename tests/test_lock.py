"""The lock agrees with the ranges of pyproject.toml, and environment.yml installs from it."""

from __future__ import annotations

import re
from pathlib import Path

import tomllib
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]


def _lock() -> dict[str, Version]:
    pins = {}
    for line in (ROOT / "requirements-lock.txt").read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.\-]+)==([^\s;]+)", line)
        if m:
            pins[canonicalize_name(m.group(1))] = Version(m.group(2))
    return pins


def _declared() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in project["optional-dependencies"].values():
        reqs += [Requirement(r) for r in extra if not r.startswith("geostyle_lab")]
    return reqs


def test_every_declared_dependency_is_pinned_within_its_range():
    pins = _lock()
    for req in _declared():
        name = canonicalize_name(req.name)
        if name == "torch":  # installed first by the Makefile (TORCH_SPEC), not from the lock
            assert name not in pins
            continue
        assert name in pins, f"{req.name} is not in requirements-lock.txt (run make lock)"
        assert pins[name] in req.specifier, f"lock pins {req.name}=={pins[name]}, outside {req.specifier}"


def test_pins_file_and_environment_yml_use_the_lock():
    pins = _lock()
    for line in (ROOT / "requirements-pins.in").read_text().splitlines():
        if "==" in line and not line.startswith("#"):
            name, version = line.split("==")
            if canonicalize_name(name) != "torch":
                assert pins[canonicalize_name(name)] == Version(version.strip())
    env = (ROOT / "environment.yml").read_text()
    assert "-r requirements-lock.txt" in env
    makefile = (ROOT / "Makefile").read_text()
    assert "pip install -q -r $(LOCK)" in makefile and "LOCK    := requirements-lock.txt" in makefile
