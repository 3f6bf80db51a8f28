"""report.md of a run: the outcome, the expectations, the key numbers and the figures."""

from __future__ import annotations

from pathlib import Path

from grapple.records.run_record import FAULTS, UPPER_BOUND_EXPECTATIONS


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def expectations_table(expectations: dict) -> list[str]:
    """report.md's lines for the [expect] table: met, not met, or not measured (a key this kind of run
    cannot measure, e.g. ground truth on a HIL bridge, which does not fail the run)."""
    if not expectations:
        return []
    met = all(e["ok"] is not False for e in expectations.values())
    unmeasured = sum(e["ok"] is None for e in expectations.values())
    verdict = ("all met" if met else "NOT MET") + (f" ({unmeasured} not measured by this run)" if unmeasured else "")
    cell = {True: "yes", False: "**no**", None: "not measured"}

    def expected(key: str, value) -> str:
        return f"<= {_fmt(value)}" if key in UPPER_BOUND_EXPECTATIONS else _fmt(value)

    return [f"Expectations: {verdict}", "", "| key | expected | found | ok |", "|---|---|---|---|",
            *(f"| {k} | {expected(k, e['expected'])} | {_fmt(e['found'])} | {cell[e['ok']]} |"
              for k, e in expectations.items()), ""]


def fault_name(code: int) -> str:
    """A planner fault code as people read it: its name, and the number the FMU's `fault` output gives."""
    return f"{FAULTS[code]} ({code})" if 0 <= code < len(FAULTS) else f"unknown fault ({code})"


# when a run's figures deserve a second look, though its expectations are met (report.md and the console)
DEADLINE_MISS_SHARE = 0.005  # of a HIL loop's cycles
RATE_DROPPED_SHARE = 0.01  # of the Zenoh samples a HIL bridge took: samples beyond their rate limit and its burst
LIMIT_RATIO = 1.2  # joint rate or acceleration (before capture) this far above the planner's limits (the physics plants reach 1.06)


def warnings_of(s: dict) -> list[str]:
    """What in a summary crosses the thresholds above: a HIL loop that missed its deadlines or dropped
    bunched samples, and joints that moved faster than the planner's limits before the capture."""
    said = []
    timing, zenoh = s.get("timing"), s.get("zenoh")
    if timing and timing.get("cycles"):
        misses, cycles = timing["deadline_misses"], timing["cycles"]
        if misses > DEADLINE_MISS_SHARE * cycles:
            said.append(f"{misses} deadline misses in {cycles} cycles (more than {DEADLINE_MISS_SHARE:.1%}): the loop did "
                        "not keep its period, so the outcome and the latencies may be the machine's, not the planner's")
    if zenoh:
        taken = sum(zenoh.get(k, 0) for k in ("poses", "frames", "imu", "global_poses"))
        if taken and zenoh.get("rate_dropped", 0) > RATE_DROPPED_SHARE * taken:
            said.append(f"{zenoh['rate_dropped']} Zenoh samples dropped as faster than their rate (of {taken} taken, more "
                        f"than {RATE_DROPPED_SHARE:.0%}): beyond their rate limit and burst (a flood, or a publisher "
                        "that stalled longer than the burst covers)")
    for key, what in (("max_joint_rate_ratio", "joint rate"), ("max_joint_accel_ratio_before_capture", "joint acceleration")):
        value = s.get(key)
        if value is not None and value > LIMIT_RATIO:
            said.append(f"{key} {value:.2f}: the measured {what} went {value:.2f} x the planner's limit before the capture "
                        f"(above {LIMIT_RATIO}); on a rig, often jitter in the measured rates")
    return said


QUANTITIES = ("time_to_tracking_point_s", "time_to_capture_s", "max_offset_in_entry_m", "min_clearance_before_capture_m",
              "max_joint_rate_ratio", "max_joint_accel_ratio_before_capture", "max_joint_accel_ratio_after_capture",
              "min_joint_limit_margin_rad", "safe_stop", "fault", "aborts", "momentum_drift_linear",
              "momentum_drift_angular", "sim_time_s", "wall_time_s", "realtime_factor")


def write_report(s: dict, out_dir: Path, files: list[str]) -> Path:
    """report.md of any run, co-simulation or HIL rehearsal, from its summary.json content (one
    contract, docs/run_summary.md): the keys a path did not measure (null) are left out."""
    hil = s["timing"] is not None
    outcome = "**captured**" if s["captured"] else "**not captured**"
    contact = "contact before capture" if s["contact_before_capture"] else "no contact before capture"
    kind = "HIL rehearsal" if hil else "Run"
    lines = [f"# {kind} `{s['scenario']}`", "",
             f"{s['plant']} plant, {s['robot']} robot, mode {s['mode']}, limiter {s['limiter']}, seed {s['seed']}, "
             f"FMI {s['fmi_version']}: {outcome}, {contact}; phases {' -> '.join(s['phases'])}; "
             f"fault {fault_name(s['fault'])}.", ""]
    if s.get("stop_reason"):
        lines += [f"**Interrupted** ({s['stop_reason']}) at t = {s['sim_time_s']:.2f} s: this record ends there.", ""]
    lines += expectations_table(s["expectations"])
    if "OUT_OF_REACH" in (s.get("aborts") or []) and not s["captured"]:
        lines += ["The planner gave up on reach (OUT_OF_REACH): it judged the capture point beyond the arm with the base's "
                  "recoil. `grapple reach` on the scenario's file says whether the target is in reach from robot.initial_q "
                  "and proposes a placement that is.", ""]
    if warnings := warnings_of(s):
        lines += ["Worth a second look:", "", *(f"- {w}" for w in warnings), ""]
    shown = {k: fault_name(s[k]) if k == "fault" else ", ".join(s[k]) or "none" if k == "aborts" else _fmt(s[k])
             for k in QUANTITIES if s.get(k) is not None or k == "time_to_capture_s"}
    lines += ["| quantity | value |", "|---|---|"] + [f"| {k} | {v} |" for k, v in shown.items()]
    lines += ["", "max_joint_accel_ratio_after_capture is the grasp's impulse on the joints (the target's momentum "
              "taken up by the arm), not a command: the limiter bounds the ratio before capture.", ""]
    if s["camera"] is not None:
        lines += [f"Camera: {', '.join(f'{k} {v}' for k, v in s['camera'].items())}.", ""]
    if hil:
        lines += ["| loop | value |", "|---|---|", *(f"| {k} | {v} |" for k, v in s["timing"].items()), "",
                  "| frames | value |", "|---|---|", *(f"| can.{k} | {v} |" for k, v in s["can"].items()),
                  *(f"| drives.{k} | {v} |" for k, v in s["drives"].items()),
                  *(f"| zenoh.{k} | {v} |" for k, v in s["zenoh"].items()), ""]
    lines += [f"![{name}]({name})" for name in files if name.endswith(".png")]
    lines += ["", "Files: " + ", ".join(f"`{name}`" for name in files + ["report.md"]), ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines))
    return path
