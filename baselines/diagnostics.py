"""Why a policy scores what it scores: diagnostics of benchmark rows, read from the hidden
ground truth after the fact (no agent sees them).

- :func:`errors_table`: per policy, the kinds of the final model's top test detections
  (:mod:`wsl_gym.metrics.errors`) and the precision / recall of its pseudo-labels.
- :func:`coverage_table`: what an AL or learned row's ``queried_frames`` cover: the
  classes with a non-difficult object in them, the stream sequences they come from, the
  k-centre cost of the image-level features (the mean Euclidean distance from each stream
  frame to its nearest queried frame, the quantity k-means spreads its picks to lower),
  and where in the episode the queries fall.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from baselines.benchmark import AL_POLICIES, pooled_share
from baselines.evaluation import agent_group
from wsl_gym.data import Scenario

__all__ = ["coverage_table", "errors_table", "query_coverage"]

ERROR_KINDS = ("correct", "localisation", "confusion", "background")


def query_coverage(scenario: Scenario, image_features: np.ndarray,
                   frames: Sequence[int]) -> dict[str, float]:
    """``classes``, ``sequences`` and ``feature_cost`` of stream ``frames`` (indices)."""
    stream = scenario.stream
    if len(image_features) != len(stream):
        raise ValueError(f"{len(image_features)} image features for {len(stream)} stream "
                         f"frames of {scenario.root}")
    bad = [i for i in frames if not 0 <= i < len(stream)]
    if bad:
        raise IndexError(f"stream frames {bad[:5]} outside 0..{len(stream) - 1} of "
                         f"{scenario.root}")
    classes = {int(c) for i in frames
               for c, hard in zip(stream[i].labels, stream[i].difficult, strict=True)
               if not hard}
    cost = float("nan")
    if len(frames):
        X = np.asarray(image_features, dtype=np.float64)
        Q = X[list(frames)]
        d2 = (X * X).sum(1)[:, None] - 2 * X @ Q.T + (Q * Q).sum(1)[None]
        cost = float(np.sqrt(np.maximum(d2.min(1), 0)).mean())
    return {"classes": len(classes), "sequences": len({stream[i].sequence for i in frames}),
            "feature_cost": cost}


def coverage_table(rows: Sequence[dict], scenarios: dict[str, tuple[Scenario, np.ndarray]]
                   ) -> str:
    """Markdown: per scenario, AL policy or learned agent (rows ``<algo>:NAME_s<seed>``
    pooled over seeds) and budget, the mean over trials of the queried frames' coverage
    and where the queries fall, beside the test mAP (×100); then per scenario and budget
    the Spearman correlation over the AL rows of test mAP with each coverage figure (the
    feature cost negated: lower is better covered; its mean is over the runs that
    queried). ``scenarios`` maps a row's scenario
    name to the scenario and its stream image features."""
    from scipy.stats import spearmanr

    lines = ["| scenario | AL policy or agent | budget | queries | classes covered | sequences "
             "covered | feature cost | queries at (median, last) | test mAP |",
             "|---|---|---|---|---|---|---|---|---|"]
    corr = ["", "| scenario | budget | AL rows | ρ(mAP, classes) | ρ(mAP, sequences) | "
            "ρ(mAP, −feature cost) |", "|---|---|---|---|---|---|"]
    for name, (scenario, features) in scenarios.items():
        mine = [r for r in rows if r["scenario"] == name and (r["policy"] in AL_POLICIES
                                                               or ":" in r["policy"])]
        covered = [query_coverage(scenario, features, r["queried_frames"]) for r in mine]
        al = [r for r in mine if r["policy"] in AL_POLICIES]
        coverage = [c for r, c in zip(mine, covered, strict=True) if r["policy"] in AL_POLICIES]
        for budget in sorted({r["budget"] for r in al}):
            runs = [r for r in al if r["budget"] == budget]
            cov = [c for r, c in zip(al, coverage, strict=True) if r["budget"] == budget]
            m = [r["map_test"] for r in runs]
            cells = []
            for k, sign in (("classes", 1), ("sequences", 1), ("feature_cost", -1)):
                x = [sign * c[k] for c in cov]
                varied = len(set(x)) > 1 and len(set(m)) > 1
                cells.append(f"{spearmanr(m, x)[0]:.2f}" if varied else "-")  # ρ undefined
            corr.append(f"| {name} | {budget} | {len(runs)} | " + " | ".join(cells) + " |")
        n_classes = len(scenario.class_names)
        n_sequences = len({f.sequence for f in scenario.stream})
        learned = sorted({agent_group(r["policy"]) for r in mine if ":" in r["policy"]})
        for policy in [*AL_POLICIES, *learned]:
            for budget in sorted({r["budget"] for r in mine
                                  if agent_group(r["policy"]) == policy}):
                key = (policy, budget)
                runs = [r for r in mine if (agent_group(r["policy"]), r["budget"]) == key]
                cov = [c for r, c in zip(mine, covered, strict=True)
                       if (agent_group(r["policy"]), r["budget"]) == key]
                mean = {k: np.mean([c[k] for c in cov]) for k in ("classes", "sequences")}
                lines.append(
                    f"| {name} | {policy} | {budget} | "
                    f"{np.mean([r['queries_used'] for r in runs]):.1f} | "
                    f"{mean['classes']:.1f} of {n_classes} | "
                    f"{mean['sequences']:.1f} of {n_sequences} | {_mean_cost(cov)} | "
                    f"{_positions(runs)} | "
                    f"{100 * np.mean([r['map_test'] for r in runs]):.1f} |")
    return "\n".join(lines + corr) + "\n"


def _mean_cost(coverage: Sequence[dict[str, float]]) -> str:
    """The mean feature cost over the runs that queried (a run without queries has
    none); ``-`` when none did."""
    costs = [c["feature_cost"] for c in coverage if not np.isnan(c["feature_cost"])]
    return f"{np.mean(costs):.2f}" if costs else "-"


def _positions(runs: Sequence[dict], key: str = "queried_frames") -> str:
    """Where the runs' queries (or the frames of another ``key``: ``pseudo_label_frames``)
    fall, as shares of their episodes (0: the first frame, 1: the last): the median over
    all of them and the mean over runs of the last one. ``-`` when a run lacks
    ``first_frame`` or ``key`` (rows written before they were recorded)."""
    if any("first_frame" not in r or not r.get("frames") or key not in r for r in runs):
        return "-"
    share = [[(q - r["first_frame"]) / max(r["frames"] - 1, 1) for q in r[key]]
             for r in runs]
    last = [s[-1] for s in share if s]
    if not last:
        return "none"
    return f"{np.median(np.concatenate(share)):.2f}, {np.mean(last):.2f}"


def errors_table(rows: Sequence[dict]) -> str:
    """Markdown: per scenario, policy and budget with ``test_errors`` in its rows, the test
    mAP (×100), the share of each kind among the top detections, the pseudo-labels'
    precision and recall ("-" without pseudo-labels), and the pseudo-label actions: how
    many (mean over trials) and where they fall (median, last; as shares of the episode).
    Rows of learned agents (``<algo>:NAME_s<seed>``) are pooled over seeds."""
    lines = ["| scenario | policy | budget | trials | test mAP | " + " | ".join(ERROR_KINDS)
             + " | pseudo-label precision | pseudo-label recall | pseudo-label negatives on / "
             "near objects | pseudo-label actions | pseudo-label actions at (median, last) |",
             "|---|---|---|---|---|" + "---|" * len(ERROR_KINDS) + "---|---|---|---|---|"]
    keys = sorted({(r["scenario"], agent_group(r["policy"]), r["budget"]) for r in rows
                   if r.get("test_errors")}, key=lambda k: (k[0], _order(k[1]), k[1], k[2]))
    for scenario, policy, budget in keys:
        runs = [r for r in rows if (r["scenario"], agent_group(r["policy"]), r["budget"]) ==
                (scenario, policy, budget) and r.get("test_errors")]
        share = {k: np.mean([r["test_errors"][k] / r["test_errors"]["n_boxes"] for r in runs])
                 for k in ERROR_KINDS}
        kinds = [f"{100 * share[k]:.0f}%" for k in ERROR_KINDS]
        precision = pooled_share(runs, "pseudo_boxes_correct", "pseudo_boxes", "-")
        recall = pooled_share(runs, "pseudo_boxes_correct", "pseudo_objects", "-")
        lines.append(f"| {scenario} | {policy} | {budget} | {len(runs)} | "
                     f"{100 * np.mean([r['map_test'] for r in runs]):.1f} | "
                     + " | ".join(kinds) + f" | {precision} | {recall} | "
                     f"{_negatives(runs)} | {_actions(runs)} | "
                     f"{_positions(runs, 'pseudo_label_frames')} |")
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""


def _actions(runs: Sequence[dict]) -> str:
    """The mean pseudo-label actions a run took ("-" for rows without the count)."""
    if any("pseudo_label_actions" not in r for r in runs):
        return "-"
    return f"{np.mean([r['pseudo_label_actions'] for r in runs]):.1f}"


def _negatives(runs: Sequence[dict]) -> str:
    """Shares of the pseudo-label negatives on a hidden object (IoU >= 0.5) and on part of
    one (0.1 <= IoU < 0.5), of all of them ("-" without negatives or the diagnostic)."""
    total = sum(r.get("pseudo_negatives", 0) for r in runs)
    if not total or any("pseudo_negatives_near_objects" not in r for r in runs):
        return "-"
    on = sum(r["pseudo_negatives_on_objects"] for r in runs)
    near = sum(r["pseudo_negatives_near_objects"] for r in runs)
    return f"{100 * on / total:.0f}% / {100 * near / total:.0f}% of {total}"


def _order(policy: str) -> int:
    """Table order: the budget-free policies, the AL ones, then the rest."""
    names = ["supervised", "ss-baseline", "ss-positives", *AL_POLICIES]
    return names.index(policy) if policy in names else len(names)
