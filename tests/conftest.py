"""Shared fixtures: robot models, step functions and freshly built FMUs (once per session)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import build  # noqa: E402

ROBOTS = ("rig", "space")
VERSIONS = (2, 3)


@pytest.fixture(scope="session")
def specs():
    return build.robot_specs_from_table()


@pytest.fixture(scope="session")
def robots(specs):
    return {name: build.load_spec_robot(spec) for name, spec in specs.items()}


@pytest.fixture(scope="session")
def steps(specs, robots):
    from controller.step import build_step_function

    return {name: build_step_function(robots[name], specs[name].defaults) for name in ROBOTS}


@pytest.fixture(scope="session")
def fmus(tmp_path_factory, specs, steps):
    dist = tmp_path_factory.mktemp("dist")
    return {(name, v): build.build_fmu(specs[name], v, dist, step=steps[name], log=lambda *_: None)
            for name in ROBOTS for v in VERSIONS}
