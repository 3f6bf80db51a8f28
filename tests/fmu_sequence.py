"""A canned input sequence for the planner FMU and a runner that drives it through fmpy.

Used by the FMU tests directly and, in a subprocess, by the sanitizer test.
"""

from __future__ import annotations

import sys

import numpy as np

H = 0.01


def input_sequence(n_joints: int, steps: int = 300, seed: int = 0) -> list[dict]:
    """Inputs per step: a marker drifting in front of the camera, samples every 10 steps, twist on;
    after step 200 the camera falls silent (the planner must stop safely half a second later)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.0, 1.0, n_joints)
    seq = []
    for k in range(steps):
        s = k * H
        seq.append({
            "q": q + 0.05 * np.sin(s + np.arange(n_joints)),
            "qd": 0.05 * np.cos(s + np.arange(n_joints)),
            "base_quat": [0.0, 0.0, np.sin(0.01 * s), np.cos(0.01 * s)],
            "base_omega": [0.0, 0.0, 0.02],
            "marker_pos_cam": [0.05 * np.sin(s), 0.02, 0.6 - 0.05 * s],
            "marker_quat_cam": [0.0, 0.0, 0.0, 1.0],
            "marker_vel_cam": [0.05 * np.cos(s), 0.0, -0.05],
            "marker_omega_cam": [0.0, 0.01, 0.0],
            "vision_valid": True,
            "twist_valid": True,
            "vision_seq": 1 + min(k, 200) // 10,
            "global_pos_base": [1.5, 0.1, 0.2],
            "global_quat_base": [0.0, 0.0, 1.0, 0.0],
            "global_valid": True,
            "global_seq": 1 + k // 20,
            "stop_request": k >= 280,
            "grasp_confirmed": False,  # the last steps: an outside stop request (latched by then anyway)
        })
    return seq


def run_fmu(fmu, sequence: list[dict], parameters: dict | None = None) -> list[dict]:
    """Initialize, feed the sequence, return the outputs after every step."""
    fmu.initialize(parameters=parameters)
    out = []
    for inputs in sequence:
        fmu.set(inputs)
        fmu.step(H)
        out.append(fmu.get())
    return out


def main(path: str) -> None:
    """Exercise one FMU file: two instances, NaN input, bad calls, reset (for the sanitizer build)."""
    from fmpy.fmi1 import FMICallException

    from grapple.fmi.fmu import PlannerFmu

    a, b = PlannerFmu(path, "a"), PlannerFmu(path, "b")
    seq = input_sequence(a.n_joints, 120)
    for fmu in (a, b):
        try:
            fmu.step(H)  # before initialization: an error, not a crash
        except FMICallException:
            pass
    first = run_fmu(a, seq)
    run_fmu(b, input_sequence(b.n_joints, 50, seed=3))
    a.set({"q": [np.nan] * a.n_joints, "marker_pos_cam": [np.inf, 0, 0]})
    a.step(H)
    assert a.get(["safe_stop"])["safe_stop"][0] == 1
    a.reset()
    again = run_fmu(a, seq)
    assert all(np.array_equal(x["qd_cmd"], y["qd_cmd"]) for x, y in zip(first, again, strict=True))
    a.close()
    b.close()
    print("sequence ok")


if __name__ == "__main__":
    main(sys.argv[1])
