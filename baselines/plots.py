"""The benchmark's figures: test mAP vs budget with std bands over trials (Fig. 3 in kind),
and trained agents' learning curves."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from baselines.evaluation import SEED_SUFFIX, agent_group, run_record  # noqa: E402
from wsl_gym._io import atomic_write_bytes  # noqa: E402

__all__ = ["plot_al", "plot_al_ss", "plot_learning_curves"]

COLOURS = {  # pool-based in blues, stream-based in reds / oranges, as in the paper
    "uniform-random": "#1f4e9c", "k-means": "#5fa2dd",
    "coin-flip": "#f2a541", "fixed-window": "#e4572e", "adaptive-window": "#a4161a",
}
LEARNED_COLOURS = ("#2a9d3f", "#7cc96b", "#155d27", "#a6d96a")
"""Trained agents (rows named ``<algo>:<model>``) and policies of one's own (by import path
or entry-point name) in greens, on Fig. 3."""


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


def _mean(rows: list[dict], scenario: str, policy: str) -> float | None:
    values = [r["map_test"] * 100 for r in rows
              if r["scenario"] == scenario and r["policy"] == policy]
    return float(np.mean(values)) if values else None


def _save(fig, path: str | Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _plot(rows: list[dict], scenario: str, path: str | Path, suffix: str, title: str,
          learned: bool = False) -> None:
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    if suffix:  # each combination's AL policy alone, dashed, and the SS policy alone
        for name, colour in COLOURS.items():
            b, m, _ = _curve(rows, scenario, name)
            if len(b) and len(_curve(rows, scenario, name + suffix)[0]):
                ax.plot(b, m, linestyle=":", color=colour, alpha=0.7, label=f"{name} alone")
        ss = _mean(rows, scenario, suffix.lstrip("+"))
        if ss is not None:
            ax.axhline(ss, color="black", linestyle=":", label=f"{suffix.lstrip('+')} alone")
    curves = {name + suffix: colour for name, colour in COLOURS.items()}
    if learned:  # one curve per trained agent (its seeds pooled) or policy of one's own
        rows = [{**r, "policy": agent_group(r["policy"])} for r in rows]
        agents = sorted({r["policy"] for r in rows if r["scenario"] == scenario
                         and r["budget"] and r["policy"] not in COLOURS
                         and "+" not in r["policy"]})
        curves.update({name: LEARNED_COLOURS[k % len(LEARNED_COLOURS)]
                       for k, name in enumerate(agents)})
    for name, colour in curves.items():
        b, m, s = _curve(rows, scenario, name)
        if len(b):
            ax.errorbar(b, m, yerr=s, marker="o", color=colour, capsize=3, label=name)
            ax.fill_between(b, m - s, m + s, color=colour, alpha=0.15)
    sup = _mean(rows, scenario, "supervised")
    if sup is not None:
        ax.axhline(sup, color="grey", linestyle="--", label="supervised (seed)")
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
    _save(fig, path)


def plot_al(rows: list[dict], scenario: str, path: str | Path) -> None:
    """Fig. 3 in kind: the five AL policies (and any trained agents, seeds pooled, and
    policies of one's own), test mAP vs budget, std bands."""
    _plot(rows, scenario, path, "", "AL policies", learned=True)


def plot_al_ss(rows: list[dict], scenario: str, path: str | Path) -> None:
    """The AL + SS positives-only combinations, test mAP vs budget, std bands; each AL
    policy alone (dotted) and SS positives-only alone for reference."""
    _plot(rows, scenario, path, "+ss-positives", "AL + SS positives-only")


def plot_learning_curves(models: list[str | Path], path: str | Path,
                         heldout: dict[str, dict[int, list[float]]] | None = None,
                         heldout_name: str = "held out",
                         references: dict[str, list[float]] | None = None) -> dict[str, int]:
    """Validation return against env steps of trained models (their run records'
    ``evaluations``, :func:`baselines.agents.train`): models named ``NAME_s<seed>`` are seeds
    of one agent, drawn as their mean with a band from the lowest to the highest seed at
    the evaluations all of them reached. With ``heldout`` (per model, its checkpoints'
    held-out test mAP gains per trial, :func:`baselines.agents.heldout_gains`), a second
    panel draws those the same way (each seed's mean over trials), and each of
    ``references`` (a heuristic's name -> its gains per trial,
    :func:`baselines.agents.heldout_reference_gains`) as a level line at its mean. Returns
    each agent's seed count."""
    agents: dict[str, list[dict]] = {}
    gains: dict[str, list[dict[int, float]]] = {}
    for model in models:
        record = run_record(model)
        if not record.get("evaluations"):
            raise ValueError(f"{Path(model).with_suffix('.json')} is missing or holds no "
                             f"evaluations: not a run record of `wsl-gym train`")
        name = SEED_SUFFIX.sub("", Path(model).stem)
        agents.setdefault(name, []).append(
            {e["timesteps"]: e["mean_return"] for e in record["evaluations"]})
        if heldout is not None:
            gains.setdefault(name, []).append(
                {t: float(np.mean(g)) for t, g in heldout[str(model)].items()})
    panels = [("validation return", "val mAP points gained - label cost", agents, {})]
    if heldout is not None:
        panels.append((f"held out ({heldout_name}): test mAP gain", "test mAP points over the "
                       "seed alone", gains, references or {}))
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), dpi=120,
                             squeeze=False)
    for ax, (title, ylabel, curves_of, levels_of) in zip(axes[0], panels, strict=True):
        for k, (name, curves) in enumerate(sorted(curves_of.items())):
            steps = sorted(set.intersection(*(set(c) for c in curves)))
            values = np.array([[c[t] for t in steps] for c in curves])
            colour = f"C{k % 10}"
            ax.plot(steps, values.mean(0), color=colour, marker=".",
                    label=f"{name} ({len(curves)} seed{'s' * (len(curves) > 1)})")
            ax.fill_between(steps, values.min(0), values.max(0), color=colour, alpha=0.2)
        for k, (name, levels) in enumerate(sorted(levels_of.items())):
            ax.axhline(float(np.mean(levels)), color="black", linestyle=("--", ":", "-.")[k % 3],
                       label=f"{name} ({len(levels)} trial{'s' * (len(levels) > 1)})")
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title} (band: lowest to highest seed)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)
    return {name: len(records) for name, records in agents.items()}
