"""The layout is the architecture (docs/architecture.md): grapple's subpackages in one order, each
importing only its own and those below it, and the lower packages never importing grapple. Every
import counts, also those inside functions, so no circle hides behind a late import."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("spec", "fmi", "records", "cosim", "hil", "campaign", "export")  # lowest first; cli/ and demo.py above all
LOWER = ("controller", "plants", "plant_fmu", "bus_adapters", "fmu_build", "fmu_src")


def _imports(path: Path) -> list[str]:
    modules = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            modules += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            modules.append(node.module)
    return modules


def test_grapple_subpackages_import_only_their_own_and_those_below():
    wrong = []
    for layer in LAYERS:
        for path in sorted((ROOT / "grapple" / layer).glob("*.py")):
            for module in _imports(path):
                parts = module.split(".")
                if parts[0] != "grapple" or len(parts) < 2:
                    continue
                target = parts[1]
                if target not in LAYERS or LAYERS.index(target) > LAYERS.index(layer):
                    wrong.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not wrong, "\n".join(wrong)


def test_every_grapple_module_lives_in_a_subpackage_but_the_demo():
    loose = {p.name for p in (ROOT / "grapple").glob("*.py")}
    assert loose == {"__init__.py", "demo.py"}, loose
    assert {p.name for p in (ROOT / "grapple").iterdir() if p.is_dir() and p.name != "__pycache__"} == {*LAYERS, "cli"}


def test_the_command_line_loads_only_the_command_that_runs():
    """`grapple --help` and the parser import no command's module (the physics, fmpy, Dask stay out)."""
    import subprocess
    import sys

    probe = ("import sys; from grapple.cli.main import main\n"
             "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
             "heavy = [m for m in ('pybullet', 'pinocchio', 'fmpy', 'casadi', 'distributed', 'zenoh', 'matplotlib', 'can', "
             "'grapple.cli.run', 'grapple.cli.campaign', 'grapple.cli.hil', 'grapple.cli.tools') if m in sys.modules]\n"
             "print(heavy)")
    result = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True)
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stdout


def test_the_lower_packages_never_import_grapple():
    wrong = [f"{path.relative_to(ROOT)} imports {module}" for package in LOWER for path in (ROOT / package).rglob("*.py")
             for module in _imports(path) if module.split(".")[0] == "grapple"]
    assert not wrong, "\n".join(wrong)


def test_no_module_of_grapple_imports_itself_round_a_circle():
    """Within a subpackage too, imports point one way (cosim.master -> cosim.pair, campaign.runner ->
    campaign.tasks <- campaign.dask_cluster): no circle, not even through a late import."""
    modules = {".".join(p.relative_to(ROOT).with_suffix("").parts): p for p in (ROOT / "grapple").rglob("*.py")
               if p.name != "__init__.py"}
    edges = {name: {m for m in _imports(path) if m in modules and m != name} for name, path in modules.items()}
    circles = []

    def visit(name: str, path: list[str]) -> None:
        for target in edges[name]:
            if target in path:
                circles.append(" -> ".join(path[path.index(target):] + [target]))
            elif target not in done:
                visit(target, path + [target])
        done.add(name)

    done: set[str] = set()
    for name in sorted(modules):
        if name not in done:
            visit(name, [name])
    assert not circles, "\n".join(sorted(set(circles)))
