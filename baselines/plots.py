"""The benchmark's figures: test mAP vs budget with std bands over trials (Fig. 3 in kind)."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from wsl_gym._io import atomic_write_bytes  # noqa: E402

__all__ = ["plot_al", "plot_al_ss"]

COLOURS = {  # pool-based in blues, stream-based in reds / oranges, as in the paper
    "uniform-random": "#1f4e9c", "k-means": "#5fa2dd",
    "coin-flip": "#f2a541", "fixed-window": "#e4572e", "adaptive-window": "#a4161a",
}
LEARNED_COLOURS = ("#2a9d3f", "#7cc96b", "#155d27", "#a6d96a")
"""Trained agents (rows named ``<algo>:<model>``) in greens, on Fig. 3."""


def _curve(rows: list[dict], scenario: str, policy: str) -> tuple[np.ndarray, ...]:
    budgets = sorted({r["budget"] for r in rows
                      if r["scenario"] == scenario and r["policy"] == policy})
    means, stds = [], []
    for b in budgets:
        v = [r["map_test"] * 100 for r in rows if r["scenario"] == scenario
             and r["policy"] == policy and r["budget"] == b]
        means.append(np.mean(v))
        stds.append(np.std(v))
    return np.array(budgets), np.array(means), np.array(stds)


def _plot(rows: list[dict], scenario: str, path: str | Path, suffix: str, title: str,
          learned: bool = False) -> None:
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    curves = {name + suffix: colour for name, colour in COLOURS.items()}
    if learned:
        agents = sorted({r["policy"] for r in rows
                         if r["scenario"] == scenario and ":" in r["policy"]})
        curves.update({name: LEARNED_COLOURS[k % len(LEARNED_COLOURS)]
                       for k, name in enumerate(agents)})
    for name, colour in curves.items():
        b, m, s = _curve(rows, scenario, name)
        if len(b):
            ax.plot(b, m, marker="o", color=colour, label=name)
            ax.fill_between(b, m - s, m + s, color=colour, alpha=0.15)
    sup = [r["map_test"] * 100 for r in rows
           if r["scenario"] == scenario and r["policy"] == "supervised"]
    if sup:
        ax.axhline(np.mean(sup), color="grey", linestyle="--", label="supervised (seed)")
    budgets = sorted({r["budget"] for r in rows if r["scenario"] == scenario and r["budget"]})
    ax.set_xscale("log", base=2)
    ax.set_xticks(budgets, [str(b) for b in budgets])
    ax.minorticks_off()
    ax.set_xlabel("budget (queried frames)")
    ax.set_ylabel("test mAP (VOC07, %)")
    ax.set_title(f"{title}: {scenario}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def plot_al(rows: list[dict], scenario: str, path: str | Path) -> None:
    """Fig. 3 in kind: the five AL policies (and any trained agents), test mAP vs budget,
    std bands."""
    _plot(rows, scenario, path, "", "AL policies", learned=True)


def plot_al_ss(rows: list[dict], scenario: str, path: str | Path) -> None:
    """The AL + SS positives-only combinations, test mAP vs budget, std bands."""
    _plot(rows, scenario, path, "+ss-positives", "AL + SS positives-only")
