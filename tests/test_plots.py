"""Fig. 3 draws every budgeted policy of a benchmark: the paper's, trained agents and one's own."""

from __future__ import annotations

from baselines import plots


def _rows(policy: str, budgets=(5, 10), trial_maps=(0.5, 0.6)) -> list[dict]:
    return [{"scenario": "w", "policy": policy, "budget": b, "trial": t, "map_test": m}
            for b in budgets for t, m in enumerate(trial_maps)]


def test_fig3_has_a_curve_per_budgeted_policy(tmp_path, monkeypatch) -> None:
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figures.append(fig))
    rows = [*_rows("adaptive-window"), *_rows("adaptive-window+ss-positives"),
            *_rows("maskable_ppo:agent_s0"), *_rows("maskable_ppo:agent_s1"),
            *_rows("every-kth"), *_rows("my_policies:EveryKthUnsure"),
            {"scenario": "w", "policy": "supervised", "budget": None, "trial": 0,
             "map_test": 0.4}]
    plots.plot_al(rows, "w", tmp_path / "fig3.png")
    labels = [t.get_text() for t in figures[0].axes[0].get_legend().get_texts()]
    assert sorted(labels) == ["adaptive-window", "every-kth", "maskable_ppo:agent",
                      "my_policies:EveryKthUnsure", "supervised (seed)"]
