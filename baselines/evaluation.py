"""One evaluation loop for every agent: the paper's policies and trained SB3 models."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np

from baselines.policies import Policy

__all__ = ["SB3Agent", "agent_group", "model_algo", "run_episode", "run_record"]

SEED_SUFFIX = re.compile(r"[_-]s\d+$")


def agent_group(policy: str) -> str:
    """The agent a row's policy belongs to: trained models named ``NAME_s<seed>`` are seeds
    of one agent (``maskable_ppo:b10_s3`` -> ``maskable_ppo:b10``); paper policies are
    their own group."""
    return SEED_SUFFIX.sub("", policy) if ":" in policy else policy


def run_record(model: str | Path) -> dict:
    """The run record ``<model>.json`` that :func:`baselines.agents.train` writes beside a
    model's ``.zip`` (``{}`` when there is none)."""
    path = Path(model).with_suffix(".json")
    return json.loads(path.read_text()) if path.exists() else {}


def model_algo(model: str | Path) -> str:
    """The algorithm that saved the model ``model`` (``.zip``), as its run record says:
    without the record a model cannot be loaded, so the benchmark checks this first."""
    model = Path(model)
    if not model.exists():
        raise FileNotFoundError(f"no model at {model}")
    algo = run_record(model).get("config", {}).get("algo")
    if algo is None:
        raise ValueError(f"{model.with_suffix('.json')} is missing or has no config.algo: "
                         f"cannot tell which algorithm saved {model} (wsl-gym train writes "
                         f"that run record beside the model)")
    return algo


class SB3Agent(Policy):
    """A trained Stable-Baselines3 model behind the policy interface (masks passed when the
    model takes them, as sb3-contrib's MaskablePPO does). ``trained_with``: the env
    settings of its training, whose pseudo-label mode, CIV and pseudo-label action it is
    evaluated with.

    Actions are sampled from the policy (``deterministic=False``, the default), seeded at
    each ``reset`` from the episode's seed, so an evaluation is still repeatable: querying
    is a rare action, and the argmax of a policy that queries 3% of the frames never
    queries. ``deterministic=True`` takes the argmax instead."""

    def __init__(self, model, name: str = "sb3", trained_with: dict | None = None,
                 deterministic: bool = False) -> None:
        self.model, self.name = model, name
        self.trained_with = dict(trained_with or {})
        self.deterministic = deterministic

    def episode_options(self) -> dict:
        t = self.trained_with
        return {"pseudo_label": t.get("pseudo_label", "positives"),
                "cross_validate": t.get("cross_validate", True),
                "allow_pseudo_label": t.get("allow_pseudo_label", True)}

    def reset(self, env) -> None:
        import torch

        self.env = env
        # SB3 samples from torch's global generator: seed it from the episode's seed
        torch.manual_seed(int(env.unwrapped.np_random.integers(2**31)))

    def predict(self, obs: np.ndarray, info: dict) -> int:
        kwargs = {}
        if "action_masks" in self.model.predict.__code__.co_varnames:
            kwargs["action_masks"] = self.env.unwrapped.action_masks()
        action, _ = self.model.predict(obs, deterministic=self.deterministic, **kwargs)
        return int(action)


def run_episode(policy: Policy, env, seed: int, options: dict | None = None) -> dict:
    """One episode of ``policy`` on ``env`` from ``reset(seed=seed, options=options)``; its
    summary row."""
    start = time.perf_counter()
    civ_before = getattr(env.unwrapped, "civ_counts", (0, 0))
    obs, info = env.reset(seed=seed, options=options)
    first_frame = info["frame_index"]
    policy.reset(env)
    total, terminated, truncated = 0.0, False, False
    queried, pseudo, skipped = [], [], 0
    while not (terminated or truncated):
        action = policy.predict(obs, info)
        frame = info["frame_index"]
        obs, reward, terminated, truncated, info = env.step(action)
        total += reward
        if action == 1 and not info["invalid_action"]:
            queried.append(frame)
        elif action == 2:
            pseudo.append(frame)
        else:
            skipped += 1
    # what CIV cost: its trials, and the stitched images extracted for them (the others
    # came from the caches, so this depends on what earlier episodes left there)
    civ_after = getattr(env.unwrapped, "civ_counts", (0, 0))
    return {
        "policy": getattr(policy, "name", type(policy).__name__), "seed": seed,
        "map_val": info["map_val"],
        "map_test": info.get("map_test"), "test_errors": info.get("test_errors"),
        "queries_used": info["queries_used"],
        "pseudo_labeled": info["pseudo_labeled"], "return": total,
        "pseudo_negatives": info["pseudo_negatives"],
        "pseudo_negatives_on_objects": info["pseudo_negatives_on_objects"],
        "pseudo_negatives_near_objects": info["pseudo_negatives_near_objects"],
        "pseudo_boxes": info["pseudo_boxes"],
        "pseudo_boxes_correct": info["pseudo_boxes_correct"],
        "pseudo_objects": info["pseudo_objects"],
        "first_frame": first_frame, "queried_frames": queried,
        "pseudo_label_actions": len(pseudo), "pseudo_label_frames": pseudo,
        "frames": len(queried) + len(pseudo) + skipped,
        "wall_seconds": time.perf_counter() - start,
        "civ_trials": civ_after[0] - civ_before[0], "civ_extracted": civ_after[1] - civ_before[1],
    }
