"""summary.json: the contract of a run's outcome, for co-simulations and HIL rehearsals alike.

Both paths write every key below (in this order); a key that a path cannot measure is null there
(a HIL bridge has no ground-truth path, a co-simulation no buses), and an [expect] key whose value
is null reads "not measured". `python -m grapple.records.summary > docs/run_summary.md` prints this
contract as Markdown (a test checks that the page is current).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

BOTH, COSIM, HIL = "both", "co-simulation", "HIL"


def _key(doc: str, measured_by: str = BOTH):
    return field(default=None, metadata={"doc": doc, "by": measured_by})


@dataclass
class RunSummary:
    """One run's outcome: what summary.json holds."""

    # the run
    scenario: str = _key("The scenario's name")
    plant: str = _key("The plant: kinematic, kinematic-fmu, rig, space, pybullet or fmu:PATH")
    robot: str = _key("The robot's name (a shipped robot or one of a user's robots table)")
    mode: str = _key("controller.mode: pose_only, velocity_feedback or baseline")
    limiter: str = _key("controller.limiter: table1, strict or direction")
    seed: int = _key("The seed of every noise and dropout")
    fmi_version: int = _key("The planner FMU's FMI version")
    # the outcome
    captured: bool = _key("The target was captured (the grasp held)")
    contact_before_capture: bool = _key("Robot and target touched before the capture")
    time_to_capture_s: float = _key("When the capture happened (s); null without one. HIL: on the rehearsal's clock "
                                    "(wall time since the drives were enabled), as sim_time_s and the bridge's time series")
    hold_without_capture: bool = _key("The planner ended in HOLD with nothing grasped", COSIM)
    safe_stop: bool = _key("The planner went to SAFE_STOP")
    fault: int = _key("The planner's first fault code (0: none; the codes below)")
    final_phase: str = _key("The planner's phase at the end")
    phases: list = _key("The planner's phases in the order it went through them")
    attempts: int = _key("Capture attempts begun", COSIM)
    aborts: list = _key("Why each aborted attempt was aborted (abort reason names)", COSIM)
    stop_reason: str = _key("Why the run ended before its finish rule (an operator's stop, a transport fault); null "
                            "when it did not")
    # the approach
    max_offset_in_entry_m: float = _key("Largest offset of the EE from the entry line during ENTER (m): truth in a "
                                        "co-simulation, the FMU's estimate on a HIL bridge; null when the run never entered")
    max_offset_in_entry_fmu_m: float = _key("The same, as the FMU estimated it (m)", COSIM)
    reached_tracking_point: bool = _key("The EE came within 2 cm of the true tracking point", COSIM)
    time_to_tracking_point_s: float = _key("When it first did (s)", COSIM)
    min_tracking_point_distance_m: float = _key("The closest the EE came to the tracking point (m)", COSIM)
    min_clearance_before_capture_m: float = _key("Smallest robot-target distance before the capture (m, capped at "
                                                 "0.1)", COSIM)
    contact_steps: int = _key("Communication steps with robot and target touching", COSIM)
    capture_gap_at_close_m: list = _key("The true handle-to-capture-point gap at each close command (m)", COSIM)
    marker_initially_visible: bool = _key("The marker was in the hand-eye camera's view at t = 0", COSIM)
    time_marker_first_seen_s: float = _key("The first valid camera sample (s)", COSIM)
    # the joints
    max_joint_rate_ratio: float = _key("Largest joint rate over its limit qd_max")
    max_joint_accel_ratio: float = _key("Largest joint acceleration over its limit qdd_max, the whole run")
    max_joint_accel_ratio_before_capture: float = _key("The same before the gripper closes: what the limiter bounds")
    max_joint_accel_ratio_after_capture: float = _key("The same from the gripper's close command on: the grasp's "
                                                      "impulse on the arm; null without one")
    min_joint_limit_margin_rad: float = _key("Smallest distance of a joint from its position limits (rad)", COSIM)
    # physics and sensors
    momentum_drift_linear: float = _key("Largest drift of the total linear momentum before any contact "
                                        "(relative)", COSIM)
    momentum_drift_angular: float = _key("The same for the angular momentum", COSIM)
    camera: dict = _key("The hand-eye camera's frame counters: taken, delivered, dropped, stale, unseen, non-finite",
                        COSIM)
    # time
    sim_time_s: float = _key("Simulated time (s); HIL: the rehearsal's length, wall time from the drives' "
                                "enable to the bridge's last cycle")
    wall_time_s: float = _key("Wall-clock time of the run (s); differs between identical runs")
    realtime_factor: float = _key("sim_time_s / wall_time_s; differs between identical runs")
    # the rig's interface
    fmu_error: str = _key("An FMU call that failed, and why", HIL)
    emulator_lost: bool = _key("The rig emulator stopped answering", HIL)
    emulator_truth_final: bool = _key("The emulator's final ground truth arrived", HIL)
    timing: dict = _key("The loop's timing: period, jitter and pose-to-command latency percentiles, deadline misses, "
                        "and stages_us: each stage of the cycle (waits, samples, FMU inputs and step, frames made and "
                        "signed, sent, status and records), p50 and p99 in us", HIL)
    can: dict = _key("CAN frame counters: sent, received, rejected (bad MAC, CRC, stale, ...), and `frames_before_sync`: "
                     "state frames the bridge could not verify yet because it joined a running bus (secoc: until each "
                     "node's next heartbeat and StateSync, at most 0.1 s of them; not rejections)", HIL)
    drives: dict = _key("The drives' counters, from the emulator", HIL)
    zenoh: dict = _key("Zenoh sample counters: received, rejected, stale", HIL)
    emulator: dict = _key("The emulator's counters: ticks, overruns, poses published, dropped, stale", HIL)
    live_view: dict = _key("With `grapple hil --live-view`: viewers let in and refused, requests refused, messages sent "
                           "and dropped, and the latency from the cycle that made a message to its send (p50, p99 ms)", HIL)
    bus: dict = _key("A run on FMI-LS-BUS (scenario.bus): the connection and profile, the bus's frame counters (delivered, lost, "
                     "corrupted, delayed, silenced by the faults; overflow: frames the log or a buffer had no room for), "
                     "each network FMU's (sent, received, rejected, format errors), and `fault`, `fault_reason`: why the "
                     "bus stopped the run (the planner's bus_fault; 0 and null when it did not)", COSIM)
    # the verdict
    expectations: dict = _key("Each [expect] key: expected, found, ok (true, false, or null: not measured)")

    def to_dict(self) -> dict[str, Any]:
        """summary.json's content: every key, in the contract's order."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))


def contract_markdown() -> str:
    """docs/run_summary.md."""
    lines = ["# summary.json", "", "Generated by `python -m grapple.records.summary > docs/run_summary.md` from `grapple/records/summary.py`.",
             "", __doc__.split("\n\n")[1].replace("\n", " ").strip(), "",
             "| key | type | measured by | meaning |", "|---|---|---|---|"]
    for f in dataclasses.fields(RunSummary):
        lines.append(f"| `{f.name}` | {f.type} | {f.metadata['by']} | {f.metadata['doc']} |")
    from controller.enums import AbortReason, Fault, Phase

    for title, enum in (("Phases", Phase), ("Faults (`fault`)", Fault), ("Abort reasons (`aborts`)", AbortReason)):
        lines += ["", f"## {title}", "", "| code | name |", "|---|---|", *(f"| {int(m)} | `{m.name}` |" for m in enum)]
    return "\n".join(lines)


if __name__ == "__main__":
    print(contract_markdown())
