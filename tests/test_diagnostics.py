"""Diagnostics of benchmark rows: query coverage and the error-kinds table."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.diagnostics import coverage_table, errors_table, query_coverage


def test_query_coverage_against_a_loop(tiny):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(len(tiny.stream), 5))
    frames = [0, 7, 33, 59]
    cov = query_coverage(tiny, X, frames)
    classes = set()
    for i in frames:
        f = tiny.stream[i]
        classes |= {int(c) for c, d in zip(f.labels, f.difficult, strict=True) if not d}
    cost = np.mean([min(np.linalg.norm(x - X[j]) for j in frames) for x in X])
    assert cov["classes"] == len(classes)
    assert cov["sequences"] == len({tiny.stream[i].sequence for i in frames})
    assert cov["feature_cost"] == pytest.approx(cost)
    assert query_coverage(tiny, X, list(range(len(X))))["feature_cost"] == pytest.approx(0,
                                                                                         abs=1e-6)


def test_query_coverage_refuses_bad_input(tiny):
    X = np.zeros((len(tiny.stream), 3))
    with pytest.raises(IndexError, match="outside"):
        query_coverage(tiny, X, [len(tiny.stream)])
    with pytest.raises(ValueError, match="image features"):
        query_coverage(tiny, X[:-1], [0])


def _row(policy, budget, trial, map_test, errors=None, **extra):
    return {"scenario": "tiny", "policy": policy, "budget": budget, "trial": trial,
            "map_test": map_test, "queries_used": budget, "queried_frames": [0, 20][:budget],
            "test_errors": errors, **extra}


def test_tables_average_over_trials(tiny):
    e1 = {"correct": 5, "localisation": 1, "confusion": 2, "background": 2, "ignored": 0,
          "n_boxes": 10}
    e2 = {"correct": 3, "localisation": 3, "confusion": 0, "background": 4, "ignored": 0,
          "n_boxes": 10}
    rows = [_row("ss-baseline", 0, 0, 0.5, e1, pseudo_negatives=20,
                 pseudo_negatives_on_objects=2, pseudo_negatives_near_objects=5),
            _row("ss-positives", 0, 0, 0.5, e1, pseudo_boxes=8, pseudo_boxes_correct=6,
                 pseudo_objects=12),
            _row("ss-positives", 0, 1, 0.7, e2, pseudo_boxes=2, pseudo_boxes_correct=2,
                 pseudo_objects=8),
            _row("supervised", 0, 0, 0.4, e1),
            _row("k-means", 2, 0, 0.1), _row("k-means", 2, 1, 0.3)]
    table = errors_table(rows)
    lines = table.splitlines()
    assert lines[2].startswith("| tiny | supervised | 0 | 1 | 40.0 | 50% | 10% | 20% | 20% | - |")
    assert lines[3].endswith("| - | - | 10% / 25% of 20 | - | - |")  # ss-baseline's negatives
    assert lines[4] == ("| tiny | ss-positives | 0 | 2 | 60.0 | 40% | 20% | 10% | 30% | 80% "
                        "| 40% | - | - | - |")
    assert len(lines) == 5  # k-means rows hold no errors
    cov = coverage_table(rows, {"tiny": (tiny, np.zeros((len(tiny.stream), 2)))})
    (line,) = [x for x in cov.splitlines() if x.startswith("| tiny | k-means | 2 | 2.0 |")]
    assert line.endswith("| 20.0 |")
    assert "| tiny | 2 | 2 | - | - | - |" in cov  # same frames, so no correlation
    assert errors_table(rows[4:]) == ""
    assert line.split(" | ")[7] == "-"  # rows without first_frame: no positions


def test_errors_table_pools_seeds_and_says_where_the_pseudo_labels_fall(tiny):
    e = {"correct": 5, "localisation": 1, "confusion": 2, "background": 2, "ignored": 0,
         "n_boxes": 10}
    rows = [_row("maskable_ppo:full_s0", 2, 0, 0.2, e, first_frame=10, frames=11,
                 pseudo_label_actions=2, pseudo_label_frames=[10, 20], pseudo_boxes=4,
                 pseudo_boxes_correct=3, pseudo_objects=6),
            _row("maskable_ppo:full_s1", 2, 0, 0.4, e, first_frame=0, frames=21,
                 pseudo_label_actions=1, pseudo_label_frames=[5], pseudo_boxes=6,
                 pseudo_boxes_correct=6, pseudo_objects=10),
            _row("maskable_ppo:none_s0", 2, 0, 0.3, e, first_frame=0, frames=21,
                 pseudo_label_actions=0, pseudo_label_frames=[])]
    lines = errors_table(rows).splitlines()
    assert len(lines) == 4  # one line per agent, its seeds pooled
    # 9 of 10 boxes right, 9 of 16 objects; shares 0 and 1 (seed 0), 0.25 (seed 1):
    # median 0.25, the last ones' mean (1 + 0.25) / 2
    assert lines[2] == ("| tiny | maskable_ppo:full | 2 | 2 | 30.0 | 50% | 10% | 20% | 20% "
                        "| 90% | 56% | - | 1.5 | 0.25, 0.62 |")
    assert lines[3].endswith("| - | - | - | 0.0 | none |")


def test_learned_agents_pool_seeds_and_say_where_their_queries_fall(tiny):
    rows = [_row("ppo:agent_s0", 2, 0, 0.2, queried_frames=[10, 15], first_frame=10, frames=11),
            _row("ppo:agent_s1", 2, 0, 0.4, queried_frames=[20], first_frame=0, frames=21,
                 queries_used=1),
            _row("k-means", 2, 0, 0.3, first_frame=0, frames=21)]
    cov = coverage_table(rows, {"tiny": (tiny, np.zeros((len(tiny.stream), 2)))})
    (line,) = [x for x in cov.splitlines() if x.startswith("| tiny | ppo:agent | 2 |")]
    # shares of the episode: 0 and 0.5 (seed 0), 1.0 (seed 1); median 0.5, last 0.75
    assert line.endswith("| 0.50, 0.75 | 30.0 |")
    assert line.split(" | ")[3] == "1.5"  # queries, mean over the two seeds
    (km,) = [x for x in cov.splitlines() if x.startswith("| tiny | k-means | 2 |")]
    assert km.endswith("| 0.50, 1.00 | 30.0 |")  # frames 0 and 20: the first and the last
    assert "| tiny | 2 | 1 | - | - | - |" in cov  # the correlation is over the AL rows only


def test_feature_cost_is_averaged_over_the_runs_that_queried(tiny):
    X = np.arange(len(tiny.stream), dtype=float)[:, None]  # frame i at i on a line
    rows = [_row("dqn:agent_s0", 2, 0, 0.2, queried_frames=[0], queries_used=1),
            _row("dqn:agent_s1", 2, 0, 0.4, queried_frames=[], queries_used=0),
            _row("dqn:other_s0", 2, 0, 0.1, queried_frames=[], queries_used=0)]
    cov = coverage_table(rows, {"tiny": (tiny, X)})
    (line,) = [x for x in cov.splitlines() if x.startswith("| tiny | dqn:agent | 2 |")]
    expected = query_coverage(tiny, X, [0])["feature_cost"]  # the one run that queried
    assert line.split(" | ")[6] == f"{expected:.2f}"
    (none,) = [x for x in cov.splitlines() if x.startswith("| tiny | dqn:other | 2 |")]
    assert none.split(" | ")[6] == "-"
