"""Run folders are never half-written: atomic publication, one run per --out, a full disk gives its
own exit code and leaves nothing behind, summary.json is strict JSON; and the validator holes that
used to crash runs (each refused with the key named, exit 2, nothing run)."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from grapple.records.run_record import dump_json
from grapple.spec.scenario import ScenarioError, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "hil_scenarios" / "paper_exp3_capture_static.toml"
RUN_FILES = {"summary.json", "timeseries.csv", "report.md"}


def _grapple(*args, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "grapple.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def test_a_killed_run_never_leaves_a_folder_that_looks_finished(tmp_path):
    rng = random.Random(4)
    out = tmp_path / "run"
    for _ in range(6):
        proc = _grapple("run", str(SCENARIO), "--plant", "kinematic", "--out", str(out))
        time.sleep(rng.uniform(1.0, 4.0))  # start-up, the run, or the writing of its files
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        if out.exists():
            assert RUN_FILES <= {p.name for p in out.iterdir()}, sorted(p.name for p in out.iterdir())
            json.loads((out / "summary.json").read_text())
    done = _grapple("run", str(SCENARIO), "--plant", "kinematic", "--out", str(out), "--no-figures")
    assert done.wait(timeout=300) == 0, done.stderr.read()
    assert RUN_FILES <= {p.name for p in out.iterdir()}
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]  # the killed runs' leftovers are gone
    assert not (tmp_path / ".run.lock").exists()  # a finished run removes its lock file (a killed one cannot)


def test_two_runs_on_one_out_folder_are_refused(tmp_path):
    out = tmp_path / "shared"
    first = _grapple("run", str(SCENARIO), "--plant", "kinematic", "--out", str(out), "--realtime", "--no-figures")
    try:
        deadline = time.monotonic() + 60
        lock = tmp_path / ".shared.lock"
        while not (lock.exists() and lock.read_text().strip()) and time.monotonic() < deadline:
            time.sleep(0.1)
        second = _grapple("run", str(SCENARIO), "--plant", "kinematic", "--seed", "9", "--out", str(out))
        assert second.wait(timeout=120) == 2
        assert "in use by another run" in second.stderr.read()
    finally:
        os.kill(first.pid, signal.SIGKILL)
        first.wait()


def test_a_full_disk_gives_its_exit_code_and_leaves_nothing(tiny_disk):
    proc = _grapple("run", str(SCENARIO), "--plant", "kinematic", "--out", str(tiny_disk / "run"))
    assert proc.wait(timeout=300) == 4, proc.stderr.read()
    assert "No space left on device" in proc.stderr.read()
    assert [p.name for p in tiny_disk.iterdir() if not p.name.endswith(".lock")] == []


def test_full_disk_mocked(tmp_path, monkeypatch):
    """The same without a tmpfs: the run folder's run.mcap raises ENOSPC on its first write."""
    import errno

    from grapple.cli.main import main
    from grapple.records import run_folder

    def no_space(out, record):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(out.path))

    monkeypatch.setattr(run_folder, "record_cosimulation", no_space)
    out = tmp_path / "run"
    assert main(["run", str(SCENARIO), "--plant", "kinematic", "--out", str(out), "--no-figures"]) == 4
    assert [p.name for p in tmp_path.iterdir() if not p.name.endswith(".lock")] == []


def test_the_run_writer_keeps_a_failed_write_and_its_finish_leaves_nothing(tiny_disk):
    """The writer both paths use: once a write fails (the disk is full) it is kept and later writes
    are dropped, so a streaming caller goes on (the bridge brakes); finish raises it and removes the
    hidden folder; nothing looks like a run."""
    import errno

    from grapple.records.run_folder import RunWriter

    writer = RunWriter(tiny_disk / "run", ["t", "value"])
    row = (0.0, "x" * 1000)
    for _ in range(400):  # 400 kB into a 256 kB disk
        writer.rows([row], flush=True)
    assert writer.error is not None and writer.error.errno == errno.ENOSPC
    writer.rows([row], flush=True)  # dropped, not raised
    with pytest.raises(OSError) as raised:
        writer.finish({"scenario": "none"}, {})
    assert raised.value is writer.error
    assert [p.name for p in tiny_disk.iterdir()] == []


def test_a_run_writer_closed_without_finishing_leaves_its_records_hidden(tmp_path):
    """A run that stops before its finish (a crash) leaves what it streamed in the hidden folder,
    which readers can open and the next run on the same folder removes; it never publishes."""
    from grapple.records.run_folder import RunWriter

    writer = RunWriter(tmp_path / "run", ["t", "value"])
    writer.rows([(0.0, 1.5), (0.01, 2.5)], flush=True)
    writer.close()
    (hidden,) = tmp_path.glob(".run.partial-*")
    assert (hidden / "timeseries.csv").read_text().splitlines() == ["t,value", "0.0,1.5", "0.01,2.5"]
    assert not (tmp_path / "run").exists()
    again = RunWriter(tmp_path / "run", ["t"])
    assert not hidden.exists() or hidden == again.folder  # the leftovers are gone (or reused by this process)
    again.discard()
    assert not list(tmp_path.glob(".run.partial-*"))


def test_summary_json_is_strict():
    text = dump_json({"a": math.nan, "b": [1.0, math.inf], "c": {"d": -math.inf}})
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": {"d": None}}


def _raw() -> dict:
    with open(SCENARIO, "rb") as f:
        return tomllib.load(f)


@pytest.mark.parametrize(("section", "key", "value", "message"), [
    ("controller", "parameters", {"q_min": [math.nan, 0, 0]}, "controller.parameters.q_min: must be finite"),
    ("controller", "parameters", {"qd_max": [0.5, "fast", 0.5]}, "controller.parameters.qd_max: must be a number"),
    ("controller", "parameters", {"qd_max": []}, "controller.parameters.qd_max: an empty array"),
    ("scenario", "duration_s", 5e-324, "timing.communication_step_s: must not exceed scenario.duration_s"),
    ("timing", "communication_step_s", 1e300, "timing.communication_step_s: must not exceed"),
    ("timing", "physics_step_s", 5e-324, "timing.physics_step_s"),
    ("hil", "zenoh_prefix", "", "hil.zenoh_prefix"),
    ("hil", "zenoh_prefix", "a//b", "hil.zenoh_prefix"),
    ("hil", "zenoh_prefix", "grapple/*", "hil.zenoh_prefix"),
    ("hil", "tick_lead_s", 0.004, "hil.tick_lead_s: must be at most a quarter of hil.control_period_s"),
    ("hil", "tick_lead_s", -1e-4, "hil.tick_lead_s: must be >= 0"),
    ("scenario", "fmi_version", 2.0, "scenario.fmi_version: must be one of 2, 3"),
])
def test_validator_holes_are_refused_with_the_key(section, key, value, message):
    raw = copy.deepcopy(_raw())
    raw.setdefault(section, {})[key] = value
    with pytest.raises(ScenarioError, match=message.replace("*", r"\*").replace("(", r"\(")):
        parse_scenario(raw)


@pytest.mark.parametrize(("parameters", "message"), [
    ("{ qd_max = 0.5 }", "qd_max: GrapplePlanner_rig_fmi3.fmu takes an array of 3 numbers"),
    ("{ qd_max = [0.5, 0.5] }", "takes an array of 3 numbers"),
    ("{ kp_lin = [0.5, 0.5] }", "kp_lin: GrapplePlanner_rig_fmi3.fmu takes one number"),
    ("{ max_attempts = 2.5 }", "max_attempts: GrapplePlanner_rig_fmi3.fmu takes a whole number"),
    ("{ no_such_gain = 1.0 }", "no_such_gain: GrapplePlanner_rig_fmi3.fmu has no parameter 'no_such_gain'"),
    ("{ corridor_l = 0.02 }", "has no parameter 'corridor_l'; did you mean 'corridor_L'?"),
    ("{ track_settle_time = 500.0 }", "track_settle_time: 500.0 s could never elapse in a 90 s run"),
])
def test_parameters_the_fmu_cannot_take_stop_the_run_before_it_starts(tmp_path, parameters, message):
    text = SCENARIO.read_text().replace('limiter = "table1"', f'limiter = "table1"\nparameters = {parameters}')
    scenario = tmp_path / "bad.toml"
    scenario.write_text(text)
    proc = _grapple("run", str(scenario), "--plant", "kinematic", "--out", str(tmp_path / "run"))
    assert proc.wait(timeout=300) == 2
    assert message in proc.stderr.read().replace("\n", " ")
    assert not (tmp_path / "run").exists()


def test_a_parameter_out_of_its_range_stops_the_run_before_it_starts(tmp_path):
    text = SCENARIO.read_text().replace('limiter = "table1"', 'limiter = "table1"\nparameters = { capture_margin = 1.5 }')
    scenario = tmp_path / "bad.toml"
    scenario.write_text(text)
    proc = _grapple("run", str(scenario), "--plant", "kinematic", "--out", str(tmp_path / "run"))
    assert proc.wait(timeout=300) == 2
    assert "capture_margin: must be within [0.01, 1]" in proc.stderr.read()
    assert not (tmp_path / "run").exists()


def test_validate_names_every_problem_of_the_file_and_checks_what_run_would(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(SCENARIO.read_text().replace("duration_s = 90.0", "duration_s = -1\nseedd = 3")
                   .replace("[target]", "[target]\nspeed = 2"))
    proc = _grapple("validate", str(bad))
    assert proc.wait(timeout=300) == 2
    err = proc.stderr.read()
    for problem in ("3 problems", "scenario.seedd: unknown key; did you mean 'seed'?",
                    "scenario.duration_s: must be > 0, got -1.0", "target.speed: unknown key"):
        assert problem in err
    # the FMU's parameters, as `run` checks them: names, sizes, ranges and times that cannot elapse
    bad.write_text(SCENARIO.read_text().replace('limiter = "table1"', 'limiter = "table1"\nparameters = '
                   '{ bogus = 1.0, qd_max = [1.0, 2.0], ang_weight = 50.0, track_settle_time = 1e3 }'))
    proc = _grapple("validate", str(bad))
    assert proc.wait(timeout=300) == 2
    err = proc.stderr.read().replace("\n", " ")
    for problem in ("4 problems", "bogus: GrapplePlanner_rig_fmi3.fmu has no parameter", "qd_max: GrapplePlanner_rig_fmi3.fmu "
                    "takes an array of 3 numbers", "ang_weight: must be within [1e-06, 10]",
                    "track_settle_time: 1000.0 s could never elapse in a 90 s run"):
        assert problem in err


def test_validate_names_the_schemas_and_the_fmus_problems_in_one_pass(tmp_path):
    """An unknown key, a NaN parameter, a parameter the FMU lacks and one outside its range: one run of
    `grapple validate` names all four (it once took three passes: schema, then values, then the FMU)."""
    bad = tmp_path / "bad.toml"
    bad.write_text(SCENARIO.read_text().replace("duration_s = 90.0", "duration_s = 90.0\nseedd = 3")
                   .replace('limiter = "table1"', 'limiter = "table1"\nparameters = { k_predict = nan, bogus = 1.0, '
                            'corridor_L = -1.0 }'))
    proc = _grapple("validate", str(bad))
    assert proc.wait(timeout=300) == 2
    err = proc.stderr.read().replace("\n", " ")
    for problem in ("4 problems", "scenario.seedd: unknown key", "controller.parameters.k_predict: must be finite, got nan",
                    "bogus: GrapplePlanner_rig_fmi3.fmu has no parameter", "corridor_L: must be within"):
        assert problem in err, err


@pytest.mark.parametrize("command", ["run", "paper", "campaign"])
def test_outputs_that_cannot_be_written_are_refused_before_anything_runs(tmp_path, command):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    out = blocker / "runs"
    args = {"run": ["run", str(SCENARIO), "--plant", "kinematic"], "paper": ["paper", "--plant", "kinematic"],
            "campaign": ["campaign", str(SCENARIO), "--seeds", "2"]}[command]
    proc = _grapple(*args, "--out", str(out))
    assert proc.wait(timeout=120) == 2
    err = proc.stderr.read()
    assert f"cannot write the outputs: {out}: {blocker} is a file, so nothing can be made under it" in err
    assert "Traceback" not in err
    assert blocker.read_text() == "" and not out.exists()


def test_an_out_folder_that_cannot_be_made_names_itself_and_why():
    """--out under a folder that takes no new entries (/proc, or a read-only folder) names the path asked
    for and the folder that keeps it from being made, with that folder's own error."""
    from grapple.records.folders import unwritable

    said = unwritable(Path("/proc/forbidden/x"))
    assert said.startswith("/proc/forbidden/x: cannot be made: its nearest existing folder, /proc, takes no new")


def test_an_expectation_a_run_cannot_measure_reads_not_measured_and_does_not_fail():
    from grapple.records.report import expectations_table
    from grapple.records.run_record import check_expectations

    results = check_expectations({"captured": True, "min_clearance_before_capture_m": 0.01},
                                 {"captured": True})  # a HIL bridge's summary has no clearance
    assert results["min_clearance_before_capture_m"]["ok"] is None
    lines = expectations_table(results)
    assert lines[0] == "Expectations: all met (1 not measured by this run)"
    assert "| min_clearance_before_capture_m | 0.01 | None | not measured |" in lines
    assert expectations_table(check_expectations({"captured": True}, {"captured": False}))[0] == "Expectations: NOT MET"


def test_a_rejected_value_is_printed_as_it_was_written(tmp_path):
    """A vector holding nan is shown (it once printed as a blank: the console took "[nan, ...]" for
    markup)."""
    bad = tmp_path / "nan.toml"
    text = SCENARIO.read_text()
    line = next(x for x in text.splitlines() if x.startswith("position = "))
    bad.write_text(text.replace(line, "position = [nan, 0.0, 0.1]", 1))
    proc = _grapple("validate", str(bad))
    assert proc.wait(timeout=300) == 2
    assert "must be finite, got [nan, 0.0, 0.1]" in proc.stderr.read().replace("\n", " ")


def test_figures_worth_a_second_look_are_said_in_the_report():
    """A rehearsal whose expectations are met can still have missed deadlines, dropped bunched samples
    or joints faster than the limits: report.md says so (documented thresholds), and a clean one says
    nothing."""
    from grapple.records.report import DEADLINE_MISS_SHARE, warnings_of

    clean = {"timing": {"cycles": 2000, "deadline_misses": 0}, "zenoh": {"poses": 150, "imu": 1500, "rate_dropped": 0},
             "max_joint_rate_ratio": 0.9, "max_joint_accel_ratio_before_capture": 1.0}
    assert warnings_of(clean) == []
    busy = {"timing": {"cycles": 2000, "deadline_misses": 148}, "zenoh": {"poses": 150, "imu": 1500, "rate_dropped": 668},
            "max_joint_rate_ratio": 0.9, "max_joint_accel_ratio_before_capture": 2.28}
    said = warnings_of(busy)
    assert len(said) == 3 and said[0].startswith("148 deadline misses in 2000 cycles") and DEADLINE_MISS_SHARE < 148 / 2000
    assert "668 Zenoh samples dropped" in said[1] and "max_joint_accel_ratio_before_capture 2.28" in said[2]


def test_reach_says_whether_the_target_is_in_reach_and_proposes_a_placement(tmp_path):
    """`grapple reach`: the shipped exp. 3 is in reach; moved 30 cm out it is not, and the placement it
    proposes is (the same judge, plants/reach.py); a run there gives up on reach, and its report.md
    says what to do about it."""
    from grapple.spec.scenario import load_scenario
    from plants.reach import capture_reachable

    done = subprocess.run([sys.executable, "-m", "grapple.cli", "reach", "paper_exp3_capture_static"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "in reach" in done.stdout, done.stdout + done.stderr
    far = tmp_path / "far.toml"
    far.write_text(SCENARIO.read_text().replace("position = [1.47, 0.15, 0.2]", "position = [1.77, 0.15, 0.2]"))
    done = subprocess.run([sys.executable, "-m", "grapple.cli", "reach", str(far)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 1 and "NOT in reach" in done.stdout, done.stdout + done.stderr
    proposed = json.loads(done.stdout.rsplit("target.position = ", 1)[1])
    config = load_scenario(far).plant_config
    assert not capture_reachable(config) and capture_reachable(dataclasses.replace(config, target_position=tuple(proposed)))
    proc = _grapple("run", str(far), "--plant", "kinematic", "--no-figures", "--out", str(tmp_path / "run"))
    assert proc.wait(timeout=300) == 1
    report = (tmp_path / "run" / "report.md").read_text()
    assert "gave up on reach (OUT_OF_REACH)" in report and "`grapple reach` on the scenario's file" in report, report
