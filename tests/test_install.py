"""The package as a user installs it: a wheel, into a fresh virtual environment, used from a folder
outside the checkout. The shipped scenarios, sweeps, robot models and FMU sources come with it; FMUs
are built on first use into the user's cache under the sources' hash; runs go to ./runs."""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A venv holding the wheel (its dependencies from the running interpreter's site-packages, whether
    that is the system's or a venv's, so the test needs no network), and an environment whose cache and
    working folder are fresh."""
    base = tmp_path_factory.mktemp("install")
    wheels = base / "wheels"
    source = base / "source"  # setuptools builds in the tree it is given: not in the checkout
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".git", "dist", "runs", "build", "*.egg-info", "__pycache__",
                                                                ".pytest_cache", ".ruff_cache"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels),
                    str(source)], check=True, capture_output=True, text=True)
    wheel = next(wheels.glob("grapple-*.whl"))
    env_dir = base / "venv"
    venv.EnvBuilder(system_site_packages=False, with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    # the dependencies are this interpreter's (a plain venv's too, not only the system's): its site folders
    # come after the venv's own, with their .pth files (cmeel's for pinocchio), so the wheel's grapple wins
    inner = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                           check=True, capture_output=True, text=True).stdout.strip()
    outer = [p for p in (*site.getsitepackages(), site.getusersitepackages()) if Path(p).is_dir()]
    (Path(inner) / "_running_environment.pth").write_text("".join(f"import site; site.addsitedir({p!r})\n" for p in outer))
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)],
                   check=True, capture_output=True, text=True)
    home = base / "home"
    env = {**os.environ, "XDG_CACHE_HOME": str(home / "cache"), "XDG_CONFIG_HOME": str(home / "config"),
           "PYTHONPATH": ""}
    env.pop("GRAPPLE_FMU_DIR", None)
    work = base / "work"
    work.mkdir()
    return {"wheel": wheel, "python": python, "grapple": env_dir / "bin" / "grapple", "env": env, "work": work,
            "cache": home / "cache" / "grapple"}


def _run(installed, *args, timeout=600):
    return subprocess.run([str(installed["grapple"]), *args], cwd=installed["work"], env=installed["env"],
                          capture_output=True, text=True, timeout=timeout)


def test_the_wheel_carries_the_data_the_package_needs(installed):
    names = set(zipfile.ZipFile(installed["wheel"]).namelist())
    for needed in ("hil_scenarios/paper_exp3_capture_static.toml", "campaigns/paper_claim_rig_target_speed.toml",
                   "plants/models/robots.toml", "plants/models/rig_robot.urdf", "fmu_src/fmu_instance.c",
                   "fmu_src/fmi3_wrapper.c", "bus_adapters/grapple_rig.dbc", "bus_adapters/frame_core.c",
                   "grapple/fmi/pair_loop.c", "grapple/hil/cycle.c", "fmu_build/builder.py"):
        assert needed in names, needed
    assert not any(n.startswith(("tests/", "dist/", "runs/")) for n in names)
    # every package of the checkout is in the wheel (grapple.cli was once left out, and this test's
    # environment, which borrows the running one's site folders, found it in the checkout instead)
    packages = {str(p.parent.relative_to(ROOT)) for top in ("bus_adapters", "campaigns", "controller", "fmu_build",
                                                             "fmu_src", "grapple", "hil_scenarios", "plant_fmu", "plants")
                for p in (ROOT / top).rglob("__init__.py")}
    assert {p for p in packages if f"{p}/__init__.py" not in names} == set()


def test_an_installed_user_finds_the_docs_and_the_example_robot(installed):
    """`grapple docs` names the installed documentation and example robots (the README sends users
    to docs/custom_robot.md, docs/foxglove_layout.json and the arm7 robot table), and they are there."""
    result = _run(installed, "docs")
    assert result.returncode == 0, result.stderr
    folders = dict(line.split(": ", 1) for line in result.stdout.splitlines() if not line.startswith(" "))
    docs, examples = Path(folders["documentation"]), Path(folders["example robots"])
    assert docs.is_relative_to(installed["python"].parents[1]) and examples.is_relative_to(installed["python"].parents[1])
    for name in ("custom_robot.md", "foxglove_layout.json", "scenarios.md", "hil.md"):
        assert (docs / name).is_file(), name
    assert "[arm7]" in (examples / "arm7.toml").read_text() and (examples / "arm7_capture.toml").is_file()


def test_an_installed_grapple_runs_a_capture_from_any_folder(installed):
    """The venv's copy is the one imported (not the checkout's), FMUs land in the cache keyed by the
    sources' hash, the run folder in ./runs of the current folder."""
    where = subprocess.run([str(installed["python"]), "-c", "import grapple, grapple.cli.main, fmu_build.locations as l; "
                            "print(grapple.__file__); print(grapple.cli.main.__file__); print(l.CHECKOUT); print(l.fmu_folder())"],
                           cwd=installed["work"], env=installed["env"], capture_output=True, text=True, check=True)
    module, cli, checkout, folder = where.stdout.split()
    assert Path(module).is_relative_to(installed["python"].parents[1]) and checkout == "False"
    assert Path(cli).is_relative_to(installed["python"].parents[1]), cli  # the command's own code, the wheel's
    assert Path(folder).parent == installed["cache"] / "fmus" and len(Path(folder).name) == 16
    result = _run(installed, "run", "paper_exp3_capture_static", "--plant", "kinematic-fmu", "--no-figures")
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    (folder_written,) = (installed["work"] / "runs").glob("paper_exp3_capture_static_kinematic-fmu_seed*")
    summary = json.loads((folder_written / "summary.json").read_text())
    assert summary["captured"] and not summary["contact_before_capture"]
    built = sorted(p.name for p in Path(folder).glob("*.fmu"))
    assert built == ["GrapplePlanner_rig_fmi3.fmu", "GrapplePlant_rig_fmi3.fmu"]


def test_grapple_build_out_writes_where_asked_and_run_takes_that_fmu(installed):
    out = installed["work"] / "my_fmus"
    result = _run(installed, "build", "--robot", "rig", "--fmi", "2", "--kind", "planner", "--out", str(out))
    assert result.returncode == 0, result.stderr[-2000:]
    fmu = out / "GrapplePlanner_rig_fmi2.fmu"
    assert fmu.is_file()
    result = _run(installed, "run", "paper_exp4_moving_target", "--plant", "kinematic", "--fmi", "2", "--fmu", str(fmu),
                  "--no-figures", "--out", str(installed["work"] / "exp4"))
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert json.loads((installed["work"] / "exp4" / "summary.json").read_text())["captured"]
    result = _run(installed, "validate", str(ROOT / "hil_scenarios" / "corridor_switch_entry.toml"))
    assert result.returncode == 0, result.stderr
