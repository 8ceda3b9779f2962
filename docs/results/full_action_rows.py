"""What a full-action agent did, from a benchmark's rows: per seed of ``--agent`` and budget, the
queries spent, pseudo-label actions, frames pseudo-labeled with positives, pseudo-label
precision and test mAP, beside the AL + SS combination; and, over all the agents' episodes
of a budget, Spearman's rho between the paired difference to the combination (same trial)
and the queries spent, and the frames pseudo-labeled.

    python docs/results/full_action_rows.py results/full-WORLD ... [--agent GROUP] > OUT.md
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from baselines.evaluation import agent_group

COMBINATION = "adaptive-window+ss-positives"


def line(scenario: str, name: str, rows: list[dict]) -> str:
    boxes = sum(r["pseudo_boxes"] for r in rows)
    correct = sum(r["pseudo_boxes_correct"] for r in rows)
    precision = f"{correct:,} of {boxes:,} ({100 * correct / boxes:.1f}%)" if boxes else "-"
    means = [np.mean([r[k] for r in rows])
             for k in ("queries_used", "pseudo_label_actions", "pseudo_labeled")]
    return (f"| {scenario} | {name} | {rows[0]['budget']} | {len(rows)} | {means[0]:.1f} | "
            f"{means[1]:.0f} | {means[2]:.0f} | {precision} | "
            f"{100 * np.mean([r['map_test'] for r in rows]):.1f} |")


def main(folders: list[str], agent: str) -> None:
    print("| scenario | policy or agent | budget | episodes | queries | pseudo-label actions | "
          "frames pseudo-labeled | pseudo-label precision | test mAP |")
    print("|---|---|---|---|---|---|---|---|---|")
    rhos = []
    for folder in folders:
        rows = json.loads((Path(folder) / "results.json").read_text())["rows"]
        for budget in sorted({r["budget"] for r in rows if r["budget"] > 0}):
            of_budget = [r for r in rows if r["budget"] == budget]
            scenario = of_budget[0]["scenario"]
            combination = [r for r in of_budget if r["policy"] == COMBINATION]
            by_seed = defaultdict(list)
            for r in of_budget:
                if agent_group(r["policy"]) == agent:
                    by_seed[r["policy"]].append(r)
            print(line(scenario, COMBINATION, combination))
            for name in sorted(by_seed):
                print(line(scenario, name, by_seed[name]))
            agents = [r for name in sorted(by_seed) for r in by_seed[name]]
            print(line(scenario, f"{agent}, all seeds", agents))
            reference = {r["trial"]: r["map_test"] for r in combination}
            gain = [r["map_test"] - reference[r["trial"]] for r in agents]
            rhos.append((scenario, budget, len(agents),
                         spearmanr(gain, [r["queries_used"] for r in agents]),
                         spearmanr(gain, [r["pseudo_labeled"] for r in agents])))
    print("\n| scenario | budget | agent episodes | ρ(Δ to the combination, queries) | "
          "ρ(Δ, frames pseudo-labeled) |")
    print("|---|---|---|---|---|")
    for scenario, budget, n, queries, pseudo in rhos:
        print(f"| {scenario} | {budget} | {n} | {queries.statistic:.2f} (p = {queries.pvalue:.3f})"
              f" | {pseudo.statistic:.2f} (p = {pseudo.pvalue:.3f}) |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("folders", nargs="+", help="benchmark results folders")
    parser.add_argument("--agent", default="maskable_ppo:mppo_full_b10",
                        help="the agent (its seeds' group, as compare names it)")
    args = parser.parse_args()
    main(args.folders, args.agent)
