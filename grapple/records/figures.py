"""The paper's figures for a run (Figs. 4 to 7), plus an overview of the run over time.

path_xy.png: the EE path in the world X-Y plane and relative to the target, with the capture-zone
circle, the capture interface, the tracking point, the ideal entry line and the max-offset lines.
attitudes.png: the interface attitude, the EE-to-interface line-of-sight angle and the EE attitude.
overview.png: phase, offsets against the corridor, capture error, clearance and joint rates.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from grapple.records.run_record import PHASES, RunRecord  # noqa: E402

# by phase: APPROACH blue and HOLD magenta, far apart (a reader told purple from blue badly at 2-point dots)
PHASE_COLOURS = ("#bbbbbb", "#1f77b4", "#2ca02c", "#ff7f0e", "#d62728", "#e377c2", "#000000", "#8c564b")


def _frames(series: dict, name: str) -> tuple[np.ndarray, np.ndarray]:
    pos = np.stack([series[f"{name}_{c}"] for c in "xyz"], axis=1)
    quat = np.stack([series[f"{name}_{c}"] for c in ("qx", "qy", "qz", "qw")], axis=1)
    return pos, quat


def _rotate_into(quat: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """R(quat)^T v for each row (world vectors into the frame's coordinates)."""
    x, y, z, w = quat.T
    q_vec = np.stack([-x, -y, -z], axis=1)  # the conjugate rotates world into the frame
    t = 2 * np.cross(q_vec, vectors)
    return vectors + w[:, None] * t + np.cross(q_vec, t)


def _phase_background(ax, t: np.ndarray, phase: np.ndarray) -> None:
    changes = np.flatnonzero(np.diff(phase)) + 1
    starts = np.concatenate([[0], changes])
    ends = np.concatenate([changes, [len(t) - 1]])
    for s, e in zip(starts, ends, strict=True):
        ax.axvspan(t[s], t[e], color=PHASE_COLOURS[int(phase[s])], alpha=0.08, lw=0)


def _phase_legend(ax, phase: np.ndarray, loc: str = "upper right") -> None:
    """A legend of the phase shading, kept beside any legend the axes get later."""
    seen = sorted({int(p) for p in phase})
    handles = [plt.Line2D([], [], color=PHASE_COLOURS[p], lw=6, alpha=0.4) for p in seen]
    ax.add_artist(ax.legend(handles, [PHASES[p] for p in seen], loc=loc, fontsize=7, ncol=len(seen),
                            title="phase (shading)", title_fontsize=7))


def _geometry_row(phase: np.ndarray, captured: np.ndarray | None) -> tuple[int, str]:
    """The row at which to draw the entry geometry of a (possibly moving) target, and its label: the
    capture if there was one, else the start of the entry, else the end of the run."""
    if captured is not None and captured.any():
        return int(np.argmax(captured)), "at capture"
    entry = np.flatnonzero(np.isin(phase, [PHASES.index(p) for p in ("ENTER", "CAPTURE", "HOLD")]))
    return (int(entry[0]), "at the start of the entry") if entry.size else (len(phase) - 1, "at the end")


def _entry_geometry(ax, tracking: np.ndarray, capture: np.ndarray, interface: np.ndarray, corridor: float,
                    radius: float, when: str) -> None:
    """The ideal entry line, the max-offset lines, the capture zone, the capture interface and the
    tracking point in the X-Y plane, labelled with when they were (a moving target carries them along)."""
    d = capture - tracking
    d /= np.linalg.norm(d)
    n = np.array([-d[1], d[0], 0.0])
    ax.plot([tracking[0], capture[0]], [tracking[1], capture[1]], "k-", lw=1.2, label=f"ideal entry line ({when})")
    for side in (1, -1):
        a, b = tracking + side * corridor * n, capture + side * corridor * n
        ax.plot([a[0], b[0]], [a[1], b[1]], "k--", lw=0.8, label="max-offset lines" if side == 1 else None)
    ax.add_patch(Circle(capture[:2], radius, fill=False, color="tab:red", lw=1.2, label=f"capture zone ({when})"))
    ax.plot(*interface[:2], "s", color="tab:red", ms=6, label=f"capture interface ({when})")
    ax.plot(*tracking[:2], "^", color="tab:green", ms=7, label="tracking point")


def _contacts(ax, positions: np.ndarray, contact_steps: np.ndarray, captured: np.ndarray) -> None:
    """Where the EE was when contact steps were counted before the capture: the failures to see first."""
    hits = np.flatnonzero((np.diff(contact_steps, prepend=0) > 0) & (captured < 0.5))
    if hits.size:
        ax.plot(positions[hits, 0], positions[hits, 1], "x", color="tab:red", ms=8, mew=2,
                label=f"contact before capture ({hits.size} rows)")


def path_figure(record: RunRecord, path: Path) -> Path:
    s, geo, summ = record.series, record.geometry, record.summary
    L, radius = geo["corridor_L"], geo["capture_radius"]
    ee, _ = _frames(s, "ee")
    iface, iface_q = _frames(s, "interface")
    capture = np.stack([s[f"capture_point_{c}"] for c in "xyz"], axis=1)
    tracking = np.stack([s[f"tracking_point_{c}"] for c in "xyz"], axis=1)
    phase = s["phase"].astype(int)
    fig, (ax_w, ax_t) = plt.subplots(1, 2, figsize=(13, 5.6))
    # (a) world X-Y, with the entry geometry where the target was at capture (or when the entry began)
    k, when = _geometry_row(phase, s["captured"])
    when = f"{when}, t = {s['t'][k]:.1f} s"
    for p in sorted(set(phase)):
        m = phase == p
        ax_w.plot(ee[m, 0], ee[m, 1], ".", ms=2, color=PHASE_COLOURS[p], label=f"EE origin: {PHASES[p]}")
    ax_w.plot(iface[:, 0], iface[:, 1], "-", color="0.4", lw=1, label="capture interface (path)")
    _entry_geometry(ax_w, tracking[k], capture[k], iface[k], L, radius, when)
    _contacts(ax_w, ee, s["contact_steps"], s["captured"])
    ax_w.plot(*ee[0, :2], "o", color="k", ms=5, label="EE start")
    ax_w.set_aspect("equal", adjustable="datalim")
    ax_w.set_xlabel("X (m)")
    ax_w.set_ylabel("Y (m)")
    ax_w.set_title("EE path, world X-Y")
    ax_w.legend(fontsize=7, loc="best")
    ax_w.grid(alpha=0.3)
    # (b) relative to the target: along the entry line (from the capture point) and across it
    rel = _rotate_into(iface_q, ee - iface)
    cap_T = _rotate_into(iface_q, capture - iface)[0]
    trk_T = _rotate_into(iface_q, tracking - iface)[0]
    for p in sorted(set(phase)):
        m = phase == p
        ax_t.plot(rel[m, 0], rel[m, 1], ".", ms=2, color=PHASE_COLOURS[p])
    _entry_geometry(ax_t, trk_T, cap_T, np.zeros(3), L, radius, "fixed to the target")
    _contacts(ax_t, rel, s["contact_steps"], s["captured"])
    ax_t.set_xlabel("x of the capture interface (m)")
    ax_t.set_ylabel("y of the capture interface (m)")
    ax_t.set_title("EE path relative to the target")
    ax_t.grid(alpha=0.3)
    ax_t.set_aspect("equal", adjustable="datalim")
    outcome = "captured" if summ["captured"] else "not captured"
    contact = "contact before capture" if summ["contact_before_capture"] else "no contact"
    fig.suptitle(f"{summ['scenario']} ({summ['plant']} plant, {summ['mode']}): {outcome}, {contact}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def attitude_figure(record: RunRecord, path: Path) -> Path:
    s = record.series
    t, phase = s["t"], s["phase"].astype(int)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    _phase_background(ax, t, phase)
    ax.plot(t, s["interface_attitude_deg"], label="capture-interface attitude (capture heading)", color="tab:red")
    ax.plot(t, s["line_of_sight_deg"], label="line of sight EE -> interface", color="tab:blue")
    ax.plot(t, s["ee_attitude_deg"], label="EE attitude (approach axis)", color="tab:green", ls="--")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("heading in the X-Y plane (deg)")
    ax.set_title(f"{record.summary['scenario']}: attitudes (paper Fig. 6)")
    ax.grid(alpha=0.3)
    _phase_legend(ax, phase)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def overview_figure(record: RunRecord, path: Path) -> Path:
    s, geo = record.series, record.geometry
    t, phase = s["t"], s["phase"].astype(int)
    n = sum(1 for k in s if k.startswith("qd_cmd"))
    fig, axes = plt.subplots(5, 1, figsize=(10, 12), sharex=True)
    for ax in axes:
        _phase_background(ax, t, phase)
        ax.grid(alpha=0.3)
    axes[0].step(t, phase, where="post", color="k")
    axes[0].set_yticks(range(len(PHASES)), PHASES, fontsize=7)
    axes[0].set_ylabel("phase")
    _phase_legend(axes[0], phase)
    axes[1].plot(t, s["offset_m"], label="offset from the entry line (truth)")
    axes[1].plot(t, s["offset_fmu_m"], label="offset (FMU estimate)", alpha=0.7)
    axes[1].axhline(geo["corridor_L"], color="k", ls="--", lw=0.8, label="corridor L")
    axes[1].set_ylabel("m")
    axes[1].set_yscale("log")
    axes[1].legend(fontsize=7)
    axes[2].plot(t, s["capture_error_m"], label="handle to capture point (truth)")
    axes[2].plot(t, s["clearance_m"], label="robot-target clearance (capped 0.1 m)")
    axes[2].axhline(geo["capture_radius"], color="tab:red", ls="--", lw=0.8, label="capture radius")
    axes[2].set_ylabel("m")
    axes[2].set_yscale("log")
    axes[2].legend(fontsize=7)
    sample_error = 1000 * s["interface_sample_error_m"]
    # before the first camera sample the filter holds no estimate: its "error" there is the target's distance
    first = int(np.argmax(np.isfinite(sample_error))) if np.isfinite(sample_error).any() else len(t)
    estimate_error = np.where(np.arange(len(t)) >= first, 1000 * s["interface_estimate_error_m"], np.nan)
    axes[3].plot(t, sample_error, ".", ms=2, color="0.6", label="camera sample (as received)")
    axes[3].plot(t, estimate_error, color="tab:green", label="target-state filter (what the planner uses), from the first sample")
    axes[3].set_ylabel("interface position\nerror (mm)")
    axes[3].set_yscale("log")
    axes[3].legend(fontsize=7)
    for i in range(n):
        axes[4].plot(t, s[f"qd{i + 1}"], label=f"qd{i + 1}")
    axes[4].set_ylabel("joint rate (rad/s)")
    axes[4].set_xlabel("t (s)")
    axes[4].legend(fontsize=7, ncol=n)
    fig.suptitle(f"{record.summary['scenario']}: run overview")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_figures(record: RunRecord, out_dir: Path) -> list[Path]:
    return [path_figure(record, out_dir / "path_xy.png"), attitude_figure(record, out_dir / "attitudes.png"),
            overview_figure(record, out_dir / "overview.png")]


def hil_path_figure(truth: list[dict], summary: dict, geometry: dict, path: Path) -> Path:
    """The EE and the capture interface in the X-Y plane during a HIL rehearsal, from the rig's ground
    truth (the emulator publishes it at 10 Hz), with the entry geometry of `geometry` (the FMU's
    capture_point_T, tracking_point_T, corridor_L and capture_radius) as in the co-simulation's figure."""
    rows = [r for r in truth if "ee" in r and r.get("started")]
    fig, ax = plt.subplots(figsize=(7, 5.6))
    if rows:
        ee = np.array([r["ee"] for r in rows])
        iface = np.array([r["interface"] for r in rows])
        ax.plot(ee[:, 0], ee[:, 1], ".", ms=2, color="tab:blue", label="EE origin")
        ax.plot(iface[:, 0], iface[:, 1], "-", color="0.4", lw=1, label="capture interface (path)")
        captured = np.array([float(r["captured"]) for r in rows])
        if "interface_quat" in rows[0]:
            k, when = _geometry_row(np.zeros(len(rows), dtype=int), captured)
            quat = np.array(rows[k]["interface_quat"])[None]
            into_world = quat * [-1, -1, -1, 1]  # rotating into the conjugate's frame is rotating by the quaternion
            point = {name: iface[k] + _rotate_into(into_world, np.asarray(geometry[name], dtype=float)[None])[0]
                     for name in ("capture_point_T", "tracking_point_T")}
            _entry_geometry(ax, point["tracking_point_T"], point["capture_point_T"], iface[k], geometry["corridor_L"],
                            geometry["capture_radius"], f"{when}, t = {rows[k]['t']:.1f} s")
        _contacts(ax, ee, np.array([r["contact_steps"] for r in rows]), captured)
        ax.plot(*ee[0, :2], "o", color="k", ms=5, label="EE start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    outcome = "captured" if summary["captured"] else "not captured"
    ax.set_title(f"HIL {summary['scenario']}: {outcome}, stop: {summary['stop_reason'] or 'none'}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def hil_figure(series: dict[str, np.ndarray], summary: dict, path: Path) -> Path:
    """A HIL rehearsal from the bridge's side: phase, commanded joint rates, and the time each cycle
    took from the rig's tick to the last command frame."""
    t, phase = series["t"], series["phase"].astype(int)
    n = sum(1 for k in series if k.startswith("qd_cmd"))
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for ax in axes:
        _phase_background(ax, t, phase)
        ax.grid(alpha=0.3)
    axes[0].step(t, phase, where="post", color="k")
    axes[0].set_yticks(range(len(PHASES)), PHASES, fontsize=7)
    _phase_legend(axes[0], phase)
    for i in range(n):
        axes[1].plot(t, series[f"qd_cmd{i + 1}"], label=f"qd_cmd{i + 1}")
    axes[1].set_ylabel("rad/s")
    axes[1].legend(fontsize=7, ncol=n)
    compute, timing = series["compute_ms"], summary["timing"]
    axes[2].plot(t, compute, lw=0.6)
    axes[2].axhline(timing["period_ms"], color="tab:red", ls="--", lw=0.8, label="period")
    # the scale fits the steady loop: the first cycles (first sends, first routes) would flatten it
    steady = compute[timing["warmup_cycles_excluded"]:]
    top = max(1.5 * timing["period_ms"], 1.3 * float(np.percentile(steady if steady.size else compute, 99.9)))
    off = compute > top
    if off.any():
        axes[2].plot(t[off], np.full(off.sum(), 0.96 * top), "v", color="tab:red", ms=4,
                     label=f"{off.sum()} cycle(s) off the scale, up to {compute.max():.0f} ms")
    axes[2].set_ylim(0, top)
    axes[2].set_ylabel("tick to commands sent (ms)")
    axes[2].set_xlabel("t (s since the drives were enabled)")
    axes[2].legend(fontsize=7)
    fig.suptitle(f"HIL {summary['scenario']}: latency p50/p99 {timing['pose_to_command_latency_p50_ms']:.2f}/"
                 f"{timing['pose_to_command_latency_p99_ms']:.2f} ms, jitter p99 {timing['period_jitter_p99_ms']:.2f} ms, "
                 f"stop: {summary['stop_reason'] or 'none'}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
