"""Heuristics and trained agents paired on the training world's own validation windows.

    python docs/results/validation_windows.py BUDGET WINDOWS MODEL.zip ...

Plays the adaptive and fixed windows and each model on WINDOWS 300-frame windows of
``scenarios/large-shift``'s validation range (the stream's last third, which training
never sees; reset seeds 1000, 1001, ...), query-only, observation v1, no label cost, and
prints per policy the mean return (val mAP points gained), test mAP, queries and the
median query's place in the window, then each one's paired difference in return to the
adaptive window (mean ± 95% CI over the windows).
"""

import sys

import gymnasium as gym
import numpy as np

import wsl_gym
from baselines.agents import load_agent, stream_split
from baselines.compare import confidence_interval
from baselines.evaluation import run_episode
from baselines.policies import AdaptiveWindow, FixedWindow

SCENARIO, WINDOW = "scenarios/large-shift", 300

budget, windows, models = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3:]
env = gym.make(wsl_gym.ENV_IDS[0], scenario=SCENARIO, window=WINDOW, budget=budget,
               label_cost=0.0, observation="v1", allow_pseudo_label=False,
               cross_validate=False, stream_range=stream_split(SCENARIO, 2 / 3)[1])
policies = [AdaptiveWindow(), FixedWindow()] + [load_agent(m, env) for m in models]
returns = {}
for policy in policies:
    rows = [run_episode(policy, env, seed=1000 + k,
                        options={"budget": budget, **policy.episode_options()})
            for k in range(windows)]
    returns[policy.name] = np.array([r["return"] for r in rows])
    at = np.concatenate([(np.array(r["queried_frames"]) - r["first_frame"]) / WINDOW
                         for r in rows])
    print(f"{policy.name:32s} return {returns[policy.name].mean():6.2f}  test mAP "
          f"{100 * np.mean([r['map_test'] for r in rows]):5.1f}  queries "
          f"{np.mean([r['queries_used'] for r in rows]):4.1f}  median query at "
          f"{np.median(at):.2f}", flush=True)
for name, values in returns.items():
    mean, half = confidence_interval(values - returns["adaptive-window"])
    print(f"{name:32s} paired return - adaptive-window {mean:+.2f} ± {half:.2f}")
