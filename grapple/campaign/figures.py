"""Campaign figures: capture and contact rates over two axes (heat maps; over one axis, bars with
their counts; a panel per value of a categorical axis such as the mode), and time to capture and
largest entry offset over one axis with their spread over seeds and the other axes (a run that
never entered has no entry offset, so it is left out of that panel); and the envelope's reach maps
(each cell captured, refused or impossible against the witness) as heat maps."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from grapple.spec.sweep import Sweep  # noqa: E402


def _numeric(rows: list[dict], key: str) -> bool:
    values = {r[key] for r in rows}
    return len(values) > 1 and all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)


def _split(sweep: Sweep, rows: list[dict]) -> tuple[list[str], str | None]:
    """The axes to plot over (numeric ones first, then a categorical one such as a variant axis), and
    one categorical axis with few values (the mode, the plant) to make panels of."""
    varying = [a.key for a in sweep.axes if len({r[a.key] for r in rows}) > 1]
    numeric = [k for k in varying if _numeric(rows, k)]
    categorical = [k for k in varying if k not in numeric]
    panel = min(categorical, key=lambda k: len({r[k] for r in rows})) if categorical else None
    plotted = numeric + [k for k in categorical if k != panel]
    return plotted, panel


def _ordered(sweep: Sweep, rows: list[dict], key: str) -> list:
    """The values of an axis as the sweep lists them (numbers sorted)."""
    present = {r[key] for r in rows}
    axis = next(a for a in sweep.axes if a.key == key)
    values = [v for v in dict.fromkeys(axis.grid()) if v in present]
    return sorted(values) if _numeric(rows, key) else values


def _ticks(values: list) -> list[str]:
    return [f"{v:.3g}" if isinstance(v, float) else str(v) for v in values]


def _rate(rows: list[dict], key: str) -> float:
    done = [r for r in rows if r["error"] is None]
    return float(np.mean([bool(r[key]) for r in done])) if done else np.nan


def _label(key: str) -> str:
    return key.replace("controller.parameters.", "").replace("sensors.hand_eye.", "camera ")


def _rate_bars(ax, cells: list[list[dict]], key: str, colour: str) -> None:
    """The rate of `key` in each cell (runs without an error) as a bar, with its count over the runs."""
    counts = [(sum(bool(r[key]) for r in cell), len(cell)) for cell in cells]
    rates = [k / n if n else 0.0 for k, n in counts]
    ax.bar(range(len(cells)), rates, color=colour, alpha=0.8)
    for i, ((k, n), rate) in enumerate(zip(counts, rates, strict=True)):
        ax.text(i, rate + 0.03, f"{k}/{n}" if n else "no runs", ha="center", fontsize=7)
    ax.set_ylim(0, 1.15)
    ax.set_ylabel("rate")
    ax.grid(axis="y", alpha=0.3)


def rate_maps(sweep: Sweep, rows: list[dict], path: Path) -> Path | None:
    numeric, panel_key = _split(sweep, rows)
    if not numeric:
        return None
    x_key = numeric[0]
    y_key = numeric[1] if len(numeric) > 1 else None
    panels = sorted({r[panel_key] for r in rows}, key=str) if panel_key else [None]
    fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels) + 1, 7), squeeze=False)
    xs = _ordered(sweep, rows, x_key)
    ys = _ordered(sweep, rows, y_key) if y_key else [None]
    for j, panel in enumerate(panels):
        subset = [r for r in rows if panel_key is None or r[panel_key] == panel]
        for i, (key, title, cmap) in enumerate((("captured", "capture rate", "viridis"),
                                                ("contact_before_capture", "contact rate", "magma_r"))):
            ax = axes[i][j]
            ax.set_title(f"{title}" + (f"\n{_label(panel_key)} = {panel}" if panel_key else ""), fontsize=9)
            if y_key is None:  # one axis: bars with their counts, not a heat map one cell high
                _rate_bars(ax, [[r for r in subset if r[x_key] == x and r["error"] is None] for x in xs], key,
                           "tab:green" if key == "captured" else "tab:red")
                ax.set_xticks(range(len(xs)), _ticks(xs), fontsize=7, rotation=45, ha="right")
                ax.set_xlabel(_label(x_key))
                continue
            grid = np.array([[_rate([r for r in subset if r[x_key] == x and r[y_key] == y], key) for x in xs] for y in ys])
            image = ax.imshow(grid, origin="lower", aspect="auto", vmin=0, vmax=1, cmap=cmap,
                              extent=(-0.5, len(xs) - 0.5, -0.5, len(ys) - 0.5))
            for (yi, xi), value in np.ndenumerate(grid):
                if np.isfinite(value):
                    ax.text(xi, yi, f"{value:.2f}", ha="center", va="center", fontsize=7,
                            color="white" if (value < 0.5) == (cmap == "viridis") else "black")
            ax.set_xticks(range(len(xs)), _ticks(xs), fontsize=7, rotation=45, ha="right")
            ax.set_yticks(range(len(ys)), _ticks(ys), fontsize=7)
            ax.set_xlabel(_label(x_key))
            ax.set_ylabel(_label(y_key))
            fig.colorbar(image, ax=ax, fraction=0.046)
    fig.suptitle(f"campaign {sweep.name}: {len(rows)} runs")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def outcome_lines(sweep: Sweep, rows: list[dict], path: Path) -> Path | None:
    numeric, panel_key = _split(sweep, rows)
    if not numeric:
        return None
    x_key = numeric[0]
    xs = _ordered(sweep, rows, x_key)
    positions = xs if _numeric(rows, x_key) else list(range(len(xs)))
    panels = sorted({r[panel_key] for r in rows}, key=str) if panel_key else [None]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for panel in panels:
        subset = [r for r in rows if (panel_key is None or r[panel_key] == panel) and r["error"] is None]
        label = f"{_label(panel_key)} = {panel}" if panel_key else None
        for ax, key, scale in ((axes[0], "time_to_capture_s", 1.0), (axes[1], "max_offset_in_entry_m", 1000.0)):
            stats = []
            for x in xs:
                values = np.array([r[key] for r in subset if r[x_key] == x and r[key] is not None], dtype=float) * scale
                stats.append((values.mean(), values.min(), values.max()) if values.size else (np.nan,) * 3)
            mean, low, high = np.array(stats).T
            line, = ax.plot(positions, mean, marker="o", label=label)
            ax.fill_between(positions, low, high, color=line.get_color(), alpha=0.2)
    axes[0].set_ylabel("time to capture (s), captured runs")
    axes[1].set_ylabel("largest entry offset (mm)")
    for ax in axes:
        ax.set_xlabel(_label(x_key))
        if positions is not xs:
            ax.set_xticks(positions, _ticks(xs), fontsize=7, rotation=30, ha="right")
        ax.grid(alpha=0.3)
        if panel_key:
            ax.legend(fontsize=8)
    fig.suptitle(f"campaign {sweep.name}: mean, and min to max over seeds and other axes")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def campaign_figures(sweep: Sweep, rows: list[dict], out: Path) -> list[Path]:
    written = [rate_maps(sweep, rows, out / "rates.png"), outcome_lines(sweep, rows, out / "outcomes.png")]
    return [p for p in written if p is not None]


@dataclass(frozen=True)
class ReachGrid:
    """A reach sweep's cells: its placement axes (x across, y down; y None for one axis), and per plant a
    row of cell kinds (REACH_KINDS) per y value."""

    placed: list[str]
    x_key: str
    y_key: str | None
    xs: list
    ys: list
    symbols: dict[str, list[list[str]]]


# a reach cell's kind: its colour and letter in the heat map, and its legend
REACH_KINDS = {"captured": ("tab:green", "C", "captured"), "some": ("yellowgreen", "c", "some runs captured"),
               "refused": ("tab:red", "R", "refused (the witness captures)"),
               "impossible": ("lightgrey", ".", "impossible (the witness finds no capture)"),
               "unforeseen": ("royalblue", "!", "captured where the witness found none"),
               "contact": ("black", "X", "contact before capture")}


def reach_heat_map(title: str, grid: ReachGrid, path: Path) -> Path:
    """The reach map as a heat map, a panel per plant, each cell coloured and lettered by its kind."""
    kinds = list(REACH_KINDS)
    cmap = ListedColormap([REACH_KINDS[k][0] for k in kinds])
    plants = list(grid.symbols)
    width = max(5.0, 0.45 * len(grid.xs) + 2.5)
    height = max(1.8, 0.4 * len(grid.ys) + 1.6)
    fig, axes = plt.subplots(1, len(plants), figsize=(width * len(plants), height + 0.8), squeeze=False)
    for ax, plant in zip(axes[0], plants, strict=True):
        cells = np.array([[kinds.index(k) for k in row] for row in grid.symbols[plant]])
        ax.imshow(cells[::-1], origin="lower", aspect="auto", cmap=cmap, vmin=-0.5, vmax=len(kinds) - 0.5,
                  extent=(-0.5, len(grid.xs) - 0.5, -0.5, len(grid.ys) - 0.5))
        for (yi, xi), index in np.ndenumerate(cells[::-1]):
            ax.text(xi, yi, REACH_KINDS[kinds[index]][1], ha="center", va="center", fontsize=8,
                    color="white" if kinds[index] in ("contact", "refused", "unforeseen") else "black")
        ax.set_xticks(range(len(grid.xs)), _ticks(grid.xs), fontsize=7, rotation=45, ha="right")
        ax.set_xlabel(_label(grid.x_key))
        if grid.y_key is None:
            ax.set_yticks([])
        else:
            ax.set_yticks(range(len(grid.ys)), _ticks(grid.ys[::-1]), fontsize=7)
            ax.set_ylabel(_label(grid.y_key))
        ax.set_title(plant, fontsize=9)
    fig.legend(handles=[Patch(color=REACH_KINDS[k][0], label=REACH_KINDS[k][2]) for k in kinds], loc="upper center",
               ncol=3, fontsize=7, frameon=False)
    fig.suptitle(title, fontsize=9, y=0.02, va="bottom")
    fig.tight_layout(rect=(0, 0.06, 1, 0.84))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
