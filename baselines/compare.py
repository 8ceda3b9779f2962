"""Learned agents against the best heuristics: test mAP per budget with 95% intervals.

:func:`compare_table` reads benchmark rows (``results.json``) and, per scenario, ranks the
paper's AL policies by their mean test mAP over the requested budgets, keeps the best
``n_heuristics`` and the best stream-based one (and the best AL + SS positives-only
combination and the best query-only learned agent, for agents that also pseudo-label),
and sets every learned agent beside them.
Models named ``<name>_s<seed>`` (or ``-s<seed>``) are seeds of one agent: their rows (all
seeds x trials) are pooled into one line, with the mean training time and env steps of
their run records (``<model>.json``, :func:`baselines.agents.train`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy import stats

from baselines.benchmark import AL_POLICIES, policy_name
from baselines.evaluation import agent_group, run_record
from wsl_gym import zoo

__all__ = ["STREAM_BASED", "compare_table", "confidence_interval"]

STREAM_BASED = ("coin-flip", "fixed-window", "adaptive-window")
"""The AL policies that decide frame by frame (the others read the whole pool)."""

AL_SS = tuple(f"{name}+ss-positives" for name in AL_POLICIES)
"""The benchmark's AL + SS positives-only combinations (the full-action heuristics)."""


def confidence_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of the Student-t interval of the mean (``nan`` below 2 values)."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        raise ValueError("confidence_interval needs at least one value")
    if len(v) < 2:
        return float(v.mean()), float("nan")
    half = stats.t.ppf(0.5 + level / 2, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v))
    return float(v.mean()), float(half)


def _cell(values: list[float], decimals: int = 1) -> str:
    if not values:
        return "n/a"
    mean, half = confidence_interval([100 * v for v in values])
    return (f"{mean:.{decimals}f} ± {half:.{decimals}f}" if np.isfinite(half)
            else f"{mean:.{decimals}f}")


def _run_records(models: Sequence[str | Path]) -> dict[str, list[dict]]:
    """Run records of the models, by agent group."""
    out: dict[str, list[dict]] = {}
    for model in map(zoo.resolve, map(str, models)):
        record = run_record(model)
        if not record:
            raise FileNotFoundError(f"no run record {Path(model).with_suffix('.json')} "
                                    f"beside the model {model}")
        out.setdefault(agent_group(policy_name(str(model))), []).append(record)
    return out


def _full_action(runs: list[dict]) -> bool:
    """Whether an agent's runs trained with the pseudo-label action and CIV (a full-action
    agent, set beside the best AL + SS combination too)."""
    envs = [r.get("config", {}).get("env", {}) for r in runs]
    return bool(envs) and all(e.get("allow_pseudo_label", True) and e.get("cross_validate", True)
                              for e in envs)


def _paired(rows: list[dict], name: str, ref: dict, budget: int, by_trial: bool) -> list[float]:
    """The agent group's test-mAP differences to its reference episodes at one budget."""
    by = {}
    for r in rows:
        if agent_group(r["policy"]) == name and r["budget"] == budget and (
                r["trial"], budget) in ref:
            by.setdefault(r["trial"], []).append(r["map_test"] - ref[r["trial"], budget])
    return ([float(np.mean(v)) for v in by.values()] if by_trial
            else [d for v in by.values() for d in v])


def _reference(rows: list[dict], name: str) -> dict[tuple[int, int], float]:
    """A reference's test mAP per (trial, budget): its episode's, or the mean over its
    seeds' episodes for a learned agent pooled from several seeds."""
    by: dict[tuple[int, int], list[float]] = {}
    for r in rows:
        if agent_group(r["policy"]) == name:
            by.setdefault((r["trial"], r["budget"]), []).append(r["map_test"])
    return {key: float(np.mean(v)) for key, v in by.items()}


def compare_table(rows: list[dict], budgets: Sequence[int], models: Sequence[str | Path] = (),
                  n_heuristics: int = 3, decimals: int = 1, by_trial: bool = False) -> str:
    """Markdown: per scenario with learned rows, the best ``n_heuristics`` AL policies (and
    the best stream-based one, and the best AL + SS positives-only combination when the
    rows have one) and each learned agent, test mAP (×100) mean ± 95% CI per budget over
    all their rows (seeds x trials), with n, training time and env steps; then each learned
    agent's paired difference to the best stream-based heuristic (row by row against its
    episode of the same trial, budget: the same window and seed model), and a full-action
    agent's (its run records: pseudo-label action and CIV on) to the best AL + SS one
    and to the best query-only learned agent among the ``models`` (against the mean of
    that agent's seeds on the same trial and budget).
    ``decimals``: digits after the point of every mean and half-width. ``by_trial``: each
    trial's differences averaged over the agent's seeds first, so the interval is over
    trials only (wider: the seeds of one trial share its window and its reference
    episode)."""
    records = _run_records(models)
    paired = ["", "| scenario | agent | vs | " + " | ".join(f"Δ budget {b}" for b in budgets)
              + " |", "|---|---|---|" + "---|" * len(budgets)]
    lines = ["| scenario | agent | kind | " + " | ".join(f"budget {b}" for b in budgets)
             + " | n per budget | training time per seed | env steps per seed |",
             "|---|---|---|" + "---|" * len(budgets) + "---|---|---|"]
    scenarios = sorted({r["scenario"] for r in rows if ":" in r["policy"]})
    for scenario in scenarios:
        mine = [r for r in rows if r["scenario"] == scenario and r["budget"] in budgets]

        def values(group: str, budget: int, mine=mine) -> list[float]:
            return [r["map_test"] for r in mine
                    if agent_group(r["policy"]) == group and r["budget"] == budget]

        def score(name: str) -> float:
            means = [np.mean(v) for b in budgets if (v := values(name, b))]
            return float(np.mean(means)) if len(means) == len(budgets) else -np.inf

        ranked = sorted((n for n in AL_POLICIES if score(n) > -np.inf), key=score, reverse=True)
        stream = [n for n in ranked if n in STREAM_BASED][:1]
        combined = sorted((n for n in AL_SS if score(n) > -np.inf), key=score, reverse=True)[:1]
        heuristics = (ranked[:n_heuristics] + [n for n in stream if n not in ranked[:n_heuristics]]
                      + combined)
        learned = sorted({agent_group(r["policy"]) for r in mine if ":" in r["policy"]})
        query_only = sorted((n for n in learned if records.get(n) and score(n) > -np.inf
                             and not _full_action(records[n])), key=score, reverse=True)[:1]
        for name in learned:
            full = _full_action(records.get(name, []))
            for ref_name in stream + (combined + query_only if full else []):
                ref = _reference(mine, ref_name)
                cells = [_cell(_paired(mine, name, ref, b, by_trial), decimals)
                         for b in budgets]
                paired.append(f"| {scenario} | {name} | {ref_name} | " + " | ".join(cells)
                              + " |")
        for name in heuristics + learned:
            cells = [_cell(values(name, b), decimals) for b in budgets]
            n = "/".join(str(len(values(name, b))) for b in budgets)
            if name in AL_POLICIES or name in AL_SS:
                kind = ("AL + SS" if name in AL_SS else
                        "stream-based" if name in STREAM_BASED else "pool-based")
                cost = "-", "-"
            else:
                kind, runs = "learned", records.get(name, [])
                cost = ((f"{np.mean([r['train_seconds'] for r in runs]) / 60:.1f} min",
                         f"{np.mean([r['env_steps'] for r in runs]):,.0f}")
                        if runs else ("n/a", "n/a"))
            lines.append(f"| {scenario} | {name} | {kind} | " + " | ".join(cells)
                         + f" | {n} | {cost[0]} | {cost[1]} |")
    if len(paired) > 3:
        lines += paired
    return "\n".join(lines) + "\n" if scenarios else ""
