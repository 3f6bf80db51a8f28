"""report.md of a run: the outcome, the expectations, the key numbers and the figures."""

from __future__ import annotations

from pathlib import Path

from grapple.records import RunRecord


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
    return [f"Expectations: {verdict}", "", "| key | expected | found | ok |", "|---|---|---|---|",
            *(f"| {k} | {_fmt(e['expected'])} | {_fmt(e['found'])} | {cell[e['ok']]} |" for k, e in expectations.items()), ""]


def write_report(record: RunRecord, out_dir: Path, files: list[str]) -> Path:
    s = record.summary
    outcome = "**captured**" if s["captured"] else "**not captured**"
    contact = "contact before capture" if s["contact_before_capture"] else "no contact before capture"
    lines = [f"# Run `{s['scenario']}`", "",
             f"{s['plant']} plant, {s['robot']} robot, mode {s['mode']}, limiter {s['limiter']}, seed {s['seed']}, "
             f"FMI {s['fmi_version']}: {outcome}, {contact}; phases {' -> '.join(s['phases'])}.", ""]
    lines += expectations_table(s["expectations"])
    keys = ("time_to_tracking_point_s", "time_to_capture_s", "max_offset_in_entry_m", "min_clearance_before_capture_m",
            "max_joint_rate_ratio", "max_joint_accel_ratio", "min_joint_limit_margin_rad", "safe_stop", "fault",
            "momentum_drift_linear", "momentum_drift_angular", "sim_time_s", "wall_time_s", "realtime_factor")
    lines += ["| quantity | value |", "|---|---|"] + [f"| {k} | {_fmt(s[k])} |" for k in keys] + [""]
    lines += [f"Camera: {', '.join(f'{k} {v}' for k, v in s['camera'].items())}.", ""]
    lines += [f"![{name}]({name})" for name in files if name.endswith(".png")]
    lines += ["", "Files: " + ", ".join(f"`{name}`" for name in files + ["report.md"]), ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines))
    return path
