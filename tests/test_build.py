"""build.py: bad URDFs give clear errors and leave nothing in dist/; unchanged builds are skipped;
the robot table's derived files are up to date."""

from __future__ import annotations

import pytest

from fmu_build import builder as build
from plants.models import generate

GOOD_LINK = '<link name="{n}"><inertial><mass value="1"/><inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/></inertial></link>'


def _urdf(joints: str, links=("base", "l1", "ee", "cam")) -> str:
    return "<robot name='r'>" + "".join(GOOD_LINK.format(n=n) for n in links) + joints + "</robot>"


def _joint(name, kind, parent, child, axis="0 0 1"):
    limit = '<limit lower="-1" upper="1" effort="1" velocity="1"/>' if kind in ("revolute", "prismatic") else ""
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="0.1 0 0"/><axis xyz="{axis}"/>{limit}</joint>')


ARM = _joint("j1", "revolute", "base", "l1") + _joint("e", "fixed", "l1", "ee") + _joint("c", "fixed", "ee", "cam")


@pytest.mark.parametrize(
    ("text", "args", "message"),
    [
        ("<robot name='r'><link", [], "does not parse"),
        (_urdf(ARM), ["--ee-frame", "tool0"], "frame 'tool0' not found"),
        (_urdf(ARM), ["--camera-frame", "nope"], "frame 'nope' not found"),
        (_urdf(ARM), ["--base-joint", "revolute"], "neither 'free-flyer' nor 'planar'"),
        (_urdf(_joint("w", "revolute", "world", "base") + ARM, links=("world", "base", "l1", "ee", "cam")), [],
         "base joint 'w' is of type 'revolute'"),
        (_urdf(_joint("j1", "prismatic", "base", "l1") + _joint("e", "fixed", "l1", "ee")
               + _joint("c", "fixed", "ee", "cam")), [], "joint 'j1' is prismatic"),
        (_urdf(_joint("j1", "continuous", "base", "l1") + _joint("e", "fixed", "l1", "ee")
               + _joint("c", "fixed", "ee", "cam")), [], "joint 'j1' is continuous"),
        (_urdf(ARM.replace('velocity="1"', 'velocity="0"')), [], "joint 'j1' has velocity limit 0"),
        (_urdf(ARM + _joint("b", "fixed", "base", "tool"), links=("base", "l1", "ee", "cam", "tool")),
         ["--ee-frame", "tool", "--camera-frame", "tool"], "EE frame 'tool' is on the base itself"),
        (_urdf(ARM), ["--name", "my-robot"], "'my-robot' is not a C identifier"),
        (_urdf(ARM), ["--name", "2arm"], "'2arm' is not a C identifier"),
    ],
)
def test_bad_urdf_names_the_problem(tmp_path, capsys, text, args, message):
    urdf = tmp_path / "robot.urdf"
    urdf.write_text(text)
    dist = tmp_path / "dist"
    code = build.main(["--urdf", str(urdf), "--ee-frame", "ee", "--camera-frame", "cam", "--out", str(dist), *args])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not dist.exists() or not any(dist.iterdir())


def test_user_urdf_builds_and_rebuild_is_skipped(tmp_path, capsys):
    urdf = tmp_path / "mine.urdf"
    urdf.write_text(_urdf(ARM + _joint("j2", "revolute", "base", "extra"), links=("base", "l1", "ee", "cam", "extra")))
    dist = tmp_path / "dist"
    argv = ["--urdf", str(urdf), "--ee-frame", "ee", "--camera-frame", "cam", "--out", str(dist), "--fmi", "3"]
    assert build.main(argv) == 0
    assert (dist / "GrapplePlanner_mine_fmi3.fmu").exists()
    capsys.readouterr()
    assert build.main(argv) == 0
    assert "up to date" in capsys.readouterr().out


def test_unknown_robot_is_rejected(capsys):
    assert build.main(["--robot", "moon"]) == 2
    assert "--robot moon" in capsys.readouterr().err


def test_models_and_docs_match_the_table():
    for path, text in generate.generated_files(generate.load_table()).items():
        assert path.read_text() == text, f"{path} is stale: run python -m plants.models.generate"


def test_a_sparse_model_output_is_refused_before_code_generation(tmp_path):
    """CasADi's C writes only an output's structural nonzeros: a sparse output would shift the FMU's values."""
    import casadi

    x = casadi.SX.sym("x", 2)
    sparse = casadi.Function("plant_step", [x], [casadi.vertcat(x[0], casadi.SX(1, 1))])  # a structural zero
    model = build.FmuModel("plant", "rig", (sparse,), [], (0, 0, 2, 0), (), (), build.PLANT_LOG_CATEGORIES, "", "")
    with pytest.raises(build.BuildError, match="output o0 is sparse"):
        build.generate_sources(model, "{token}", 3, tmp_path)


def test_urdf_options_set_the_planner_geometry(tmp_path, capsys):
    from fmpy import read_model_description

    urdf = tmp_path / "mine.urdf"
    urdf.write_text(_urdf(ARM))
    dist = tmp_path / "dist"
    assert build.main(["--urdf", str(urdf), "--ee-frame", "ee", "--camera-frame", "cam", "--out", str(dist), "--fmi", "3",
                       "--tracking-offset", "0.4", "--capture-offset", "0.06", "--corridor", "0.03",
                       "--capture-radius", "0.02", "--qdd-max", "2.5"]) == 0
    starts = {v.name: v.start for v in read_model_description(str(dist / "GrapplePlanner_mine_fmi3.fmu")).modelVariables}
    assert starts["tracking_point_T"] == "0.4 0.0 0.0" and starts["capture_point_T"] == "0.06 0.0 0.0"
    assert starts["corridor_L"] == "0.03" and starts["capture_radius"] == "0.02" and starts["qdd_max"] == "2.5"
    with pytest.raises(SystemExit):
        build.main(["--urdf", str(urdf), "--corridor", "-1"])
    assert "must be a positive number" in capsys.readouterr().err
    assert build.main(["--urdf", str(urdf), "--ee-frame", "ee", "--camera-frame", "cam", "--out", str(dist),
                       "--qdd-max", "1,2"]) == 2
    assert "--qdd-max: the URDF's arm has 1 joints, got 2 values" in capsys.readouterr().err
