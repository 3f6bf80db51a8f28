"""Shared fixtures: robot models, step functions and freshly built FMUs (once per session)."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fmu_build import builder as build  # noqa: E402

# the Ctrl-C tests send SIGINT to the commands they start, as a terminal would: to processes whose
# SIGINT is not ignored. A suite started with it ignored (`nohup pytest &`) would hand that on to
# every child, so the suite takes SIGINT back (a background job gets no terminal's Ctrl-C anyway).
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

ROBOTS = ("rig", "space")
VERSIONS = (2, 3)


@pytest.fixture(scope="session", autouse=True)
def rig_key(tmp_path_factory):
    """A rig key provisioned for the session (as `grapple rig-key` does on a rig): every emulator and
    bridge the tests start, and the bench helpers they call, find it through $GRAPPLE_RIG_KEY."""
    from bus_adapters.can_link import KEY_ENV, load_or_create_key

    folder = tmp_path_factory.mktemp("rig_key")
    folder.chmod(0o700)
    path = folder / "rig.key"
    load_or_create_key(path, create=True)
    os.environ[KEY_ENV] = str(path)
    return path


@pytest.fixture(scope="session")
def specs():
    return build.shipped_specs()


@pytest.fixture(scope="session")
def robots(specs):
    return {name: build.load_spec_robot(spec) for name, spec in specs.items()}


@pytest.fixture(scope="session")
def steps(specs, robots):
    from controller.step import build_step_function

    return {name: build_step_function(robots[name], specs[name].defaults) for name in ROBOTS}


@pytest.fixture
def tiny_disk(tmp_path):
    """A 256 KiB tmpfs: room for a summary, not for a whole run folder (skipped where none can be
    mounted; test_full_disk_mocked covers ENOSPC there)."""
    import subprocess

    mount = tmp_path / "tiny"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"no tmpfs can be made here ({made.stderr.decode().strip()})")
    yield mount
    if subprocess.run(["umount", str(mount)], capture_output=True).returncode != 0:
        # a file left open on it (a test that failed midway): detach it now, or it outlives the session
        subprocess.run(["umount", "-l", str(mount)], check=False)


@pytest.fixture(scope="session")
def fmus(tmp_path_factory, specs, steps):
    dist = tmp_path_factory.mktemp("dist")
    return {(name, v): build.build_fmu(specs[name], v, dist, step=steps[name], log=lambda *_: None)
            for name in ROBOTS for v in VERSIONS}


@pytest.fixture(scope="session")
def plant_fmus(tmp_path_factory, specs):
    """The kinematic plant FMUs of both robots, both FMI versions, built fresh."""
    dist = tmp_path_factory.mktemp("plant_dist")
    return {(name, v): build.build_fmu(specs[name], v, dist, kind="plant", log=lambda *_: None)
            for name in ROBOTS for v in VERSIONS}
