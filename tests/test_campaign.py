"""Campaigns: sweep validation, designs, seeds that do not depend on where runs ran, the local pool
and Dask giving the same table, resume, failing and killed runs, [expect] and the exit code."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from grapple.campaign.runner import run_campaign
from grapple.campaign.tasks import FAULTS_ENV
from grapple.cli.campaign import resolve_base
from grapple.spec.scenario import ScenarioError
from grapple.spec.sweep import parse_sweep, run_seed

ROOT = Path(__file__).resolve().parents[1]
BASE = str(ROOT / "hil_scenarios" / "paper_exp3_capture_static.toml")
VARYING = ("wall_time_s", "realtime_factor")  # the only row values that depend on the machine


def sweep_raw(**sweep) -> dict:
    """A small sweep on the kinematic plant: 2 modes x 2 target speeds x 2 seeds = 8 short runs."""
    return {"sweep": {"name": "t", "base": BASE, "seeds_per_point": 2} | sweep,
            "axes": [{"key": "scenario.plant", "values": ["kinematic"]},
                     {"key": "scenario.duration_s", "values": [20.0]},
                     {"key": "controller.mode", "values": ["pose_only", "velocity_feedback"]},
                     {"key": "target.linear_velocity[1]", "values": [0.0, 0.002]}]}


def parse(raw: dict):
    return parse_sweep(raw, None, resolve_base)


def comparable(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in VARYING} for r in sorted(rows, key=lambda r: r["index"])]


@pytest.mark.parametrize(("edit", "message"), [
    (lambda r: r["axes"].append({"key": "target.speed", "values": [1]}), "target.speed: no such key"),
    (lambda r: r["axes"].append({"key": "targets.position", "values": [[1, 0, 0]]}), "no scenario table [targets]"),
    (lambda r: r["axes"].append({"key": "scenario.duration_s[0]", "values": [1]}), "indexes a vector"),
    (lambda r: r["axes"].append({"key": "target.position[3]", "values": [1]}), "past the 3 elements"),
    (lambda r: r["axes"].append({"key": "target.rpy_deg", "values": []}), "empty axis"),
    (lambda r: r["axes"].append({"key": "target.rpy_deg[2]", "values": [1], "range": [0, 1]}), "either values or range"),
    (lambda r: r["axes"].append({"key": "target.rpy_deg[2]", "range": [2, 1], "count": 3}), "low < high"),
    (lambda r: r["axes"].append({"key": "target.rpy_deg[2]", "range": [0, 1]}), "needs a count"),
    (lambda r: r["axes"].append({"key": "target.rpy_deg[2]", "range": [0, 1], "count": 2, "scale": "log"}), "log scale"),
    (lambda r: r["axes"].append({"key": "controller.limiter", "values": ["fast"]}), "controller.limiter = 'fast'"),
    (lambda r: r["axes"].append({"key": "sensors.hand_eye.dropout", "values": [1.5]}), "must be <= 1"),
    (lambda r: r["axes"].append({"key": "scenario.seed", "values": [1]}), "seeds come from"),
    (lambda r: r["axes"].append({"key": "controller.mode", "values": ["baseline"]}), "swept twice"),
    (lambda r: r["axes"].append({"key": "target.rpy_deg[2]", "valuez": [1]}), "axes[4].valuez: unknown key"),
    (lambda r: r.update(extra={}), "[extra]: unknown table"),
    (lambda r: r["sweep"].update(base="no_such_scenario"), "sweep.base: no scenario"),
    (lambda r: r["sweep"].update(seeds_per_point=0), "sweep.seeds_per_point: must be >= 1"),
])
def test_every_bad_sweep_is_named(edit, message):
    raw = sweep_raw()
    edit(raw)
    with pytest.raises(ScenarioError) as err:
        parse(raw)
    assert message in str(err.value)


def test_grid_and_sampled_designs_have_their_size():
    grid = parse(sweep_raw())
    assert grid.run_count() == len(grid.runs()) == 8
    raw = sweep_raw(design="sobol", samples=8)
    raw["axes"].append({"key": "sensors.hand_eye.position_noise_m", "range": [0.0001, 0.005], "scale": "log"})
    raw["axes"].append({"key": "target.rpy_deg[2]", "range": [170.0, 190.0]})
    sampled = parse(raw)
    runs = sampled.runs()
    assert sampled.run_count() == len(runs) == 2 * 2 * 8 * 2  # the values axes crossed with 8 drawn points
    noise = {r.point["sensors.hand_eye.position_noise_m"] for r in runs}
    assert len(noise) == 8 and all(0.0001 <= n <= 0.005 for n in noise)
    lhs = parse(raw | {"sweep": raw["sweep"] | {"design": "lhs"}})
    assert lhs.run_count() == 64 and {r.point["target.rpy_deg[2]"] for r in lhs.runs()} != {r.point["target.rpy_deg[2]"] for r in runs}


def test_seeds_depend_on_campaign_seed_and_index_only():
    a, b = parse(sweep_raw(seed=7)).runs(), parse(sweep_raw(seed=7)).runs()
    assert [r.seed for r in a] == [r.seed for r in b] == [run_seed(7, i) for i in range(len(a))]
    assert len({r.seed for r in a}) == len(a)
    assert [r.seed for r in parse(sweep_raw(seed=8)).runs()] != [r.seed for r in a]


@pytest.fixture(scope="module")
def reference(fmus, tmp_path_factory):
    """The sweep on one local worker: the table every other executor must reproduce."""
    out = tmp_path_factory.mktemp("one_worker")
    return run_campaign(parse(sweep_raw()), out, {("rig", 3, "planner", None): fmus[("rig", 3)]}, workers=1, figures=True)


def test_one_worker_campaign_writes_its_folder(reference):
    names = {p.name for p in reference.files}
    assert {"campaign.csv", "campaign.parquet", "campaign.json", "report.md", "rates.png", "outcomes.png"} <= names
    t = reference.totals
    assert t["runs"] == 8 and t["failed"] == 0 and t["captured"] >= 6 and t["contacts_before_capture"] == 0
    import pyarrow.parquet as pq

    table = pq.read_table(reference.files[[p.name for p in reference.files].index("campaign.parquet")])
    assert table.num_rows == 8 and "target.linear_velocity[1]" in table.column_names


def test_two_workers_and_dask_give_the_same_table(reference, fmus, tmp_path):
    fmu = {("rig", 3, "planner", None): fmus[("rig", 3)]}
    two = run_campaign(parse(sweep_raw()), tmp_path / "two", fmu, workers=2, figures=False)
    dask = run_campaign(parse(sweep_raw()), tmp_path / "dask", fmu, workers=2, executor="dask", figures=False)
    assert comparable(two.rows) == comparable(reference.rows)
    assert comparable(dask.rows) == comparable(reference.rows)


def test_a_campaign_on_the_compiled_kinematic_plant_ships_its_plant_fmu(reference, fmus, plant_fmus, tmp_path):
    """kinematic-fmu runs carry the plant FMU to the workers (Dask too) and capture as the Python
    kinematic plant does (its own noise generator: the same outcomes, not the same numbers)."""
    raw = sweep_raw()
    raw["axes"][0]["values"] = ["kinematic-fmu"]
    keys = {("rig", 3, "planner", None): fmus[("rig", 3)], ("rig", 3, "plant", None): plant_fmus[("rig", 3)]}
    local = run_campaign(parse(raw), tmp_path / "local", keys, workers=2, figures=False)
    dask = run_campaign(parse(raw), tmp_path / "dask", keys, workers=2, executor="dask", figures=False)
    assert comparable(dask.rows) == comparable(local.rows)
    assert local.totals["failed"] == 0 and local.totals["contacts_before_capture"] == 0
    assert [r["captured"] for r in comparable(local.rows)] == [r["captured"] for r in comparable(reference.rows)]
    assert {r["scenario.plant"] for r in local.rows} == {"kinematic-fmu"}


def test_resume_runs_only_what_is_missing(reference, fmus, tmp_path):
    out = tmp_path / "resumed"
    shutil.copytree(reference.files[0].parent, out)
    for index in (2, 5):  # as if the campaign had been interrupted before these finished
        shutil.rmtree(out / "runs" / f"{index:06d}")
    ran = []
    result = run_campaign(parse(sweep_raw()), out, {("rig", 3, "planner", None): fmus[("rig", 3)]}, workers=2, resume=True,
                          figures=False, on_result=lambda r: ran.append(r["index"]), log=lambda _: None)
    assert sorted(ran[-2:]) == [2, 5] and len(ran) == 8 and result.ran == 2  # six read back, two run
    assert comparable(result.rows) == comparable(reference.rows)


def test_a_campaign_folder_is_not_reused_without_resume(reference, fmus):
    from grapple.campaign.tasks import CampaignError

    with pytest.raises(CampaignError, match="--resume"):
        run_campaign(parse(sweep_raw()), reference.files[0].parent, {("rig", 3, "planner", None): fmus[("rig", 3)]}, workers=1)


@pytest.mark.parametrize("executor", ["local", "dask"])
def test_a_run_that_raises_and_one_that_kills_its_worker_are_recorded(fmus, tmp_path, monkeypatch, executor):
    monkeypatch.setenv(FAULTS_ENV, "raise:1,kill:3")
    result = run_campaign(parse(sweep_raw(retries=1)), tmp_path / executor, {("rig", 3, "planner", None): fmus[("rig", 3)]},
                          workers=2, executor=executor, figures=False)
    rows = {r["index"]: r for r in result.rows}
    assert len(rows) == 8 and result.totals["failed"] == 2
    assert "injected failure in run 1" in rows[1]["error"]
    assert rows[3]["error"] and rows[3]["captured"] is None
    assert all(rows[i]["error"] is None for i in rows if i not in (1, 3))


def _cli(*args, env=None, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "grapple.cli", "campaign", *args], capture_output=True, text=True,
                          cwd=cwd, env=(os.environ | (env or {})), timeout=300)


def test_expectation_failures_are_counted_and_exit_1(tmp_path):
    raw = sweep_raw()
    raw["axes"][1]["values"] = [6.0]  # far too short to capture: [expect] captured = true fails in every run
    sweep = tmp_path / "short.toml"
    sweep.write_text(_toml(raw))
    done = _cli(str(sweep), "--out", str(tmp_path / "out"), "--no-figures")
    assert done.returncode == 1, done.stderr
    assert "8 run(s) did not meet [expect]" in done.stderr
    assert json.loads((tmp_path / "out" / "campaign.json").read_text())["expectation_failures"] == 8
    # a sweep's own [expect] holds its runs to what it names instead: these 8 do not capture and pass,
    # and report.md says what they were held to, with the captures per cell
    held = tmp_path / "held.toml"
    held.write_text(_toml(raw) + "\n[expect]\ncontact_before_capture = false\n")
    done = _cli(str(held), "--out", str(tmp_path / "held"), "--no-figures")
    assert done.returncode == 0, done.stderr
    report = (tmp_path / "held" / "report.md").read_text()
    assert "Every run is held to contact_before_capture = false (the sweep's [expect])" in report
    assert "| pose_only | 0/2 | 0/2 |" in report and "| velocity_feedback | 0/2 | 0/2 |" in report, report


def test_bad_campaign_inputs_are_refused_before_anything_is_written(tmp_path):
    raw = sweep_raw()
    raw["axes"].append({"key": "controller.parameters.no_such_gain", "values": [1.0]})
    sweep = tmp_path / "bad.toml"
    sweep.write_text(_toml(raw))
    done = _cli(str(sweep), "--out", str(tmp_path / "a"))
    assert done.returncode == 2 and "no parameter 'no_such_gain'" in done.stderr and not (tmp_path / "a").exists()
    big = tmp_path / "big.toml"
    big.write_text(_toml(sweep_raw(seeds_per_point=2000)))
    done = _cli(str(big), "--out", str(tmp_path / "b"), "--max-runs", "1000")
    assert done.returncode == 2 and "--yes" in done.stderr and not (tmp_path / "b").exists()
    good = tmp_path / "good.toml"
    good.write_text(_toml(sweep_raw()))
    done = _cli(str(good), "--out", str(tmp_path / "c"), "--scheduler", "tcp://127.0.0.1:9")
    assert done.returncode == 3 and "cannot reach the Dask scheduler" in done.stderr
    assert not (tmp_path / "c").exists()


def _toml(raw: dict) -> str:
    def value(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = ["[sweep]", *[f"{k} = {value(v)}" for k, v in raw["sweep"].items()]]
    for axis in raw["axes"]:
        lines += ["", "[[axes]]", *[f"{k} = {value(v)}" for k, v in axis.items()]]
    return "\n".join(lines) + "\n"


def test_sweep_docs_are_current():
    from grapple.spec.sweep import schema_markdown

    assert (ROOT / "docs" / "sweeps.md").read_text() == schema_markdown() + "\n", "run: python -m grapple.spec.sweep > docs/sweeps.md"


def test_the_harshest_corners_of_the_envelope_stay_contact_free(fmus, tmp_path):
    """Noise x10, every camera degradation at once, a fast target, on the kinematic plant, then the
    same corners on the pybullet rig and space robot: no contact before capture, no HOLD without a
    capture, and every run that does not capture ends in a named safe stop."""
    from grapple.campaign.envelope import corridor_width, envelope_markdown, possible_verdicts

    harsh = [{"name": "noise x10", "sensors.hand_eye.position_noise_m": 0.005, "sensors.hand_eye.angle_noise_rad": 0.02,
              "sensors.hand_eye.velocity_noise_m_s": 0.005, "sensors.hand_eye.omega_noise_rad_s": 0.02},
             {"name": "all degraded", "sensors.hand_eye.position_noise_m": 0.0015, "sensors.hand_eye.latency_s": 0.08,
              "sensors.hand_eye.rate_hz": 5.0, "sensors.hand_eye.dropout": 0.3},
             {"name": "fast target", "target.linear_velocity": [-0.012, 0.016, 0.0]}]
    results = []
    for base, plant, robot in (("paper_exp4_moving_target", "rig", "rig"), ("space_tumbling_target", "space", "space")):
        raw = {"sweep": {"name": f"harsh_{plant}", "base": base, "seeds_per_point": 2},
               "axes": [{"key": "scenario.plant", "values": ["kinematic", plant]},
                        {"key": "variant", "values": harsh[:2] + (harsh[2:] if plant == "rig" else [])}]}
        sweep = parse(raw)
        result = run_campaign(sweep, tmp_path / plant, {(robot, 3, "planner", None): fmus[(robot, 3)]}, workers=2, figures=False)
        told = []
        verdicts = possible_verdicts(sweep, fmus[(robot, 3)], workers=2, on_judged=lambda done, total, told=told: told.append((done, total)))
        assert verdicts == possible_verdicts(sweep, fmus[(robot, 3)])  # the worker processes answer as the master does
        assert told[0][0] == 0 and told[-1][0] == told[-1][1] == len(told) - 1  # progress: every answer, in order
        assert all(verdicts.values()), verdicts  # each corner is one a capture is possible in
        results.append((sweep, result.rows, verdicts, corridor_width(sweep, fmus[(robot, 3)])))
        t = result.totals
        assert t["failed"] == 0 and t["contacts_before_capture"] == 0 and t["hold_without_capture"] == 0, t
        for row in result.rows:
            assert row["captured"] or (row["safe_stop"] and row["fault"]), row
        assert t["captured"] >= t["runs"] - 1, t
    table = envelope_markdown(results, "test")
    assert "| noise x10 | kinematic | yes |" in table and "0 with contact before capture" in table
    assert "Where a capture is possible:" in table and "(goal: below it in every captured run: met)" in table


def test_ctrl_c_keeps_the_runs_done_and_resume_finishes_the_campaign(tmp_path):
    import signal
    import time

    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'[sweep]\nname = "ctrl_c"\nbase = "{BASE}"\nseeds_per_point = 12\n\n'
                     '[[axes]]\nkey = "scenario.plant"\nvalues = ["kinematic"]\n\n'
                     '[[axes]]\nkey = "scenario.duration_s"\nvalues = [20.0]\n')
    out = tmp_path / "campaign"
    command = [sys.executable, "-m", "grapple.cli", "campaign", str(sweep), "--workers", "1", "--no-figures",
               "--out", str(out)]
    proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 240
    while len(list(out.glob("runs/*/summary.json"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    said, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in said, said
    total = json.loads((out / "campaign.json").read_text())
    assert total["interrupted"] and total["planned_runs"] == 12 and 2 <= total["runs"] < 12
    assert total["failed"] == 0  # the run in progress is dropped, not recorded as a failure
    assert "--resume" in said
    done = subprocess.run(command + ["--resume"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    total = json.loads((out / "campaign.json").read_text())
    assert not total["interrupted"] and total["runs"] == 12 and total["captured"] == 12


def test_the_fmus_a_sweep_needs_follow_every_axis_that_decides_them():
    """An axis on the robot (or a variant that bundles the plant) changes which FMUs the runs need:
    each run's own (robot, FMI version) planner FMU, and the plant FMU where it runs on kinematic-fmu,
    are among those the campaign builds (an axis on scenario.robot once passed and then failed)."""
    from grapple.campaign.runner import fmus_needed
    from grapple.spec.sweep import VARIANT_KEY

    raw = sweep_raw()
    raw["axes"] = [{"key": VARIANT_KEY, "values": [
        {"name": "rig", "scenario.plant": "kinematic"},
        {"name": "rig-fmu", "scenario.plant": "kinematic-fmu", "scenario.fmi_version": 2},
        {"name": "space-fmu", "scenario.robot": "space", "scenario.plant": "kinematic-fmu",
         "robot.initial_q": [0.0, 0.3, -0.6, 0.0, 0.3, 0.0]},
        {"name": "rig-bus", "scenario.plant": "kinematic-fmu", "scenario.bus": "fmi-ls-bus"}]}]
    sweep = parse(raw)
    needed = fmus_needed(sweep)
    for run in sweep.runs():
        scenario = sweep.scenario(run)
        assert (scenario.robot, scenario.fmi_version, "planner", scenario.bus_terminal) in needed
        if scenario.plant == "kinematic-fmu":
            assert (scenario.robot, scenario.fmi_version, "plant", scenario.bus_terminal) in needed
    assert len({robot for robot, *_ in needed}) == 2 and len(needed) == 1 + 2 + 2 + 2, needed
    assert {("rig", 3, "planner", "can"), ("rig", 3, "plant", "can")} <= needed  # the network FMUs


def test_a_dask_cluster_whose_workers_lack_grapple_is_refused_naming_them(tmp_path):
    """A scheduler reached, but its worker started from an environment without grapple: the campaign
    is refused at the start (exit 2), naming the worker and what it lacks, instead of failing later as
    if the scheduler could not be reached."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    scheduler = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
                                  str(port), "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    without_grapple = ("import sys; sys.modules['grapple'] = None; "  # an environment where grapple cannot be imported
                       f"sys.argv = ['dask-worker', '{address}', '--no-nanny', '--host', '127.0.0.1', '--nthreads', '1', "
                       "'--no-dashboard']; from distributed.cli.dask_worker import main; main()")
    worker = subprocess.Popen([sys.executable, "-c", without_grapple], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              cwd=tmp_path)
    try:
        from distributed import Client

        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                with Client(address, timeout="2s") as client:
                    if client.scheduler_info()["workers"]:
                        break
            except OSError:
                pass
            time.sleep(0.5)
        proc = subprocess.run([sys.executable, "-m", "grapple.cli", "campaign", BASE, "--seeds", "2", "--plant", "kinematic",
                               "--scheduler", address, "--out", str(tmp_path / "c")], cwd=ROOT, capture_output=True,
                              text=True, timeout=300)
        said = proc.stdout + proc.stderr
        assert proc.returncode == 2 and "1 of 1 Dask workers cannot run this campaign's runs" in said, said
        assert "ModuleNotFoundError" in said and "Install grapple" in said and "Traceback" not in said
    finally:
        for p in (worker, scheduler):
            p.kill()
            p.wait()


@pytest.mark.parametrize("name", ["paper_claim_rig_target_speed", "campaigns/paper_claim_rig_target_speed.toml"])
def test_shipped_sweeps_are_found_by_name_and_by_the_readmes_path_from_any_folder(tmp_path, name):
    """From a folder that is not the checkout (as an installed package is used), the shipped sweep is
    found by its name and by the README's `campaigns/...` path: the campaign gets as far as its size."""
    proc = subprocess.run([sys.executable, "-m", "grapple.cli", "campaign", name, "--max-runs", "1",
                           "--out", str(tmp_path / "c")], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    said = proc.stdout + proc.stderr
    assert proc.returncode == 2 and "--max-runs" in said and "no such scenario or sweep" not in said, said


def test_an_unknown_campaign_name_lists_the_shipped_sweeps_too(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "grapple.cli", "campaign", "no_such_sweep"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "shipped sweeps: " in proc.stderr and "envelope_rig_static" in proc.stderr, proc.stderr


def test_a_reach_sweep_maps_each_placement_against_the_witness(tmp_path):
    """The envelope's reach map: each cell's symbol from what its runs did and the witness's verdict,
    and the goal figures (refusals where a capture is possible, captures there) counted per cell; its
    heat map has a cell of each kind's colour (and none of a contact's)."""
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import to_rgb

    from grapple.campaign.envelope import cell_key, envelope_markdown, write_reach_maps
    from grapple.campaign.figures import REACH_KINDS

    sweep = parse({"sweep": {"name": "reach_test", "base": BASE},
                   "axes": [{"key": "target.position[1]", "values": [0.1, 0.2]},
                            {"key": "target.position[0]", "values": [1.4, 1.5]}]})
    done = {"error": None, "aborts": "[]", "time_to_capture_s": 15.0, "max_offset_in_entry_m": 0.003,
            "contact_before_capture": False, "hold_without_capture": False, "fault": 0, "final_phase": "HOLD"}
    outcomes = {(0.1, 1.4): (True, True), (0.2, 1.4): (False, True), (0.1, 1.5): (False, False), (0.2, 1.5): (True, False)}
    rows, verdicts = [], {}
    for (y, x), (captured, possible) in outcomes.items():
        row = done | {"target.position[1]": y, "target.position[0]": x, "captured": captured,
                      "fault": 0 if captured else 6, "final_phase": "HOLD" if captured else "SAFE_STOP"}
        rows.append(row)
        verdicts[cell_key(sweep, row)] = possible
    table = envelope_markdown([(sweep, rows, verdicts, 0.02)], "test", "maps")
    assert "| 1.5 | . | ! |" in table and "| 1.4 | C | **R** |" in table, table  # distances down, offsets across
    assert "](maps/reach_test.png)" in table
    [image] = write_reach_maps([(sweep, rows, verdicts, 0.02)], tmp_path / "maps")
    pixels = plt.imread(image)[..., :3]

    def pixels_of(kind: str) -> int:  # a cell is about 13 000 pixels; the legend and the text add a few hundred
        return int(np.sum(np.all(np.abs(pixels - to_rgb(REACH_KINDS[kind][0])) < 0.02, axis=-1)))

    kinds = {kind: pixels_of(kind) for kind in ("captured", "refused", "impossible", "unforeseen", "contact")}
    assert min(kinds["captured"], kinds["refused"], kinds["impossible"], kinds["unforeseen"]) > 8000, kinds
    assert kinds["contact"] < 4000, kinds  # black: the letters and labels only, no cell
    assert "4 cells, 2 possible; runs captured where possible: 1 of 2 (50.0 %" in table
    assert "refusals where a capture is possible: 1 cells (goal 0: **missed**)" in table
