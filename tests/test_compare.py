"""The learned-vs-heuristics table: intervals, pooling of seeds, ranking."""

import json

import numpy as np
import pytest

from baselines.compare import compare_table, confidence_interval
from baselines.evaluation import agent_group


def test_confidence_interval_matches_the_t_table():
    values = [1.0, 2.0, 3.0, 4.0, 5.0]
    mean, half = confidence_interval(values)
    # t_{0.975, 4} = 2.7764 (printed tables); std (ddof 1) = sqrt(2.5)
    assert mean == 3.0
    assert half == pytest.approx(2.7764 * np.sqrt(2.5) / np.sqrt(5), rel=1e-4)
    assert np.isnan(confidence_interval([2.0])[1])
    with pytest.raises(ValueError):
        confidence_interval([])


def test_agent_group_pools_seeds_only_of_models():
    assert agent_group("maskable_ppo:b10_s3") == "maskable_ppo:b10"
    assert agent_group("ppo:run-s12") == "ppo:run"
    assert agent_group("adaptive-window") == "adaptive-window"


def _row(policy, budget, trial, m):
    return {"scenario": "w", "policy": policy, "budget": budget, "trial": trial, "map_test": m}


def test_compare_table_ranks_heuristics_and_pools_seeds(tmp_path):
    rows = []
    means = {"k-means": 0.80, "uniform-random": 0.78, "coin-flip": 0.70,
             "fixed-window": 0.72, "adaptive-window": 0.75}
    for name, m in means.items():
        rows += [_row(name, b, t, m + 0.01 * t) for b in (10, 40) for t in range(3)]
    for seed in range(2):
        rows += [_row(f"maskable_ppo:b10_s{seed}", b, t, 0.5) for b in (10, 40)
                 for t in range(2)]
        (tmp_path / f"b10_s{seed}.json").write_text(json.dumps(
            {"train_seconds": 60.0 * (seed + 1), "env_steps": 1000, "config": {
                "algo": "maskable_ppo"}}))
    models = [tmp_path / f"b10_s{seed}.zip" for seed in range(2)]
    table = compare_table(rows, [10, 40], models, n_heuristics=2).splitlines()
    body = [line.split(" | ")[1] for line in table[2:6]]
    # the two best, then the best stream-based one, then the learned agent
    assert body == ["k-means", "uniform-random", "adaptive-window", "maskable_ppo:b10"]
    learned = table[5]
    assert "| 50.0 ± 0.0 | 50.0 ± 0.0 | 4/4 | 1.5 min | 1,000 |" in learned
    mean, half = confidence_interval([80.0, 81.0, 82.0])
    assert f"{mean:.1f} ± {half:.1f}" in table[2]
    # paired with the adaptive window's episode of the same trial: 50 - (75 + t)
    mean, half = confidence_interval([-25.0, -26.0, -25.0, -26.0])
    cell = f"{mean:.1f} ± {half:.1f}"
    assert table[-1] == f"| w | maskable_ppo:b10 | adaptive-window | {cell} | {cell} |"
    finer = compare_table(rows, [10, 40], models, n_heuristics=2, decimals=2).splitlines()
    assert finer[-1].endswith(f"| {mean:.2f} ± {half:.2f} | {mean:.2f} ± {half:.2f} |")
    # by trial: seeds 0 and 1 averaged per trial first, -25 and -26, the interval over 2
    mean, half = confidence_interval([-25.0, -26.0])
    by_trial = compare_table(rows, [10, 40], models, n_heuristics=2, by_trial=True)
    assert by_trial.splitlines()[-1].endswith(f"| {mean:.1f} ± {half:.1f} |")


def test_compare_table_is_empty_without_learned_rows():
    assert compare_table([_row("k-means", 10, 0, 0.8)], [10]) == ""


def test_full_action_agents_are_also_paired_with_the_best_al_ss_combination_and_agent(
        tmp_path):
    means = {"adaptive-window": 0.75, "adaptive-window+ss-positives": 0.82,
             "k-means+ss-positives": 0.79}
    rows = [_row(name, 10, t, m + 0.01 * t) for name, m in means.items() for t in range(3)]
    envs = {"full": {"allow_pseudo_label": True, "cross_validate": True},
            "al": {"allow_pseudo_label": False, "cross_validate": False}}
    models = []
    for name, env in envs.items():
        rows += [_row(f"maskable_ppo:{name}_s0", 10, t, 0.8) for t in range(3)]
        (tmp_path / f"{name}_s0.json").write_text(json.dumps(
            {"train_seconds": 60.0, "env_steps": 1000,
             "config": {"algo": "maskable_ppo", "env": env}}))
        models.append(tmp_path / f"{name}_s0.zip")
    # a second seed of the query-only agent, and a weaker query-only agent: the reference
    # is the best query-only agent's mean over its seeds on the same trial
    rows += [_row("maskable_ppo:al_s1", 10, t, 0.78 - 0.02 * t) for t in range(3)]
    rows += [_row("maskable_ppo:weak_s0", 10, t, 0.6) for t in range(3)]
    for name in ("al_s1", "weak_s0"):
        (tmp_path / f"{name}.json").write_text(json.dumps(
            {"train_seconds": 60.0, "env_steps": 1000,
             "config": {"algo": "maskable_ppo", "env": envs["al"]}}))
        models.append(tmp_path / f"{name}.zip")
    table = compare_table(rows, [10], models).splitlines()
    kinds = {line.split(" | ")[1]: line.split(" | ")[2] for line in table[2:7]}
    assert kinds == {"adaptive-window": "stream-based",
                     "adaptive-window+ss-positives": "AL + SS",
                     "maskable_ppo:al": "learned", "maskable_ppo:full": "learned",
                     "maskable_ppo:weak": "learned"}
    paired = [line for line in table if line.count(" | ") == 3 and "Δ" not in line
              and "---" not in line]
    vs_aw = confidence_interval([5.0, 4.0, 3.0])
    vs_ss = confidence_interval([-2.0, -3.0, -4.0])
    vs_al = confidence_interval([1.0, 2.0, 3.0])  # 80 - (80 + 78 - 2t) / 2
    al_vs_aw = confidence_interval([5.0, 4.0, 3.0, 3.0, 0.0, -3.0])  # seeds 0 and 1
    vs_weak = confidence_interval([-15.0, -16.0, -17.0])
    cell = "{:.1f} ± {:.1f}".format
    assert paired == [
        f"| w | maskable_ppo:al | adaptive-window | {cell(*al_vs_aw)} |",
        f"| w | maskable_ppo:full | adaptive-window | {cell(*vs_aw)} |",
        f"| w | maskable_ppo:full | adaptive-window+ss-positives | {cell(*vs_ss)} |",
        f"| w | maskable_ppo:full | maskable_ppo:al | {cell(*vs_al)} |",
        f"| w | maskable_ppo:weak | adaptive-window | {cell(*vs_weak)} |"]


def test_compare_cli_refuses_negative_decimals():
    from wsl_gym.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["compare", "--decimals", "-1"])
    assert build_parser().parse_args(["compare", "--decimals", "3"]).decimals == 3
