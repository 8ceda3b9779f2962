"""A warm start for actor-critic agents: behaviour cloning of a paper policy.

``demonstrations(policy, env, episodes, seed, gamma)`` plays one of the paper's policies
(:func:`baselines.benchmark.paper_policies`) on the training env and records what it saw
and did; ``clone(model, demos)`` then fits the SB3 policy's actor to those actions (cross
entropy over the valid actions) and its critic to their discounted returns-to-go, so
that reinforcement learning starts from the heuristic instead of from a uniform policy
(as DQfD starts from demonstrations). A training run with ``imitate`` records the
demonstrations' env steps and the fit (:func:`baselines.agents.train`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["Demonstrations", "clone", "demonstrations", "returns_to_go"]


@dataclass(frozen=True)
class Demonstrations:
    """What a policy saw and did: ``observations (n, d)``, ``actions (n,)`` (those the env
    applied: an invalid pick counts as the skip it became), ``masks (n, 3)`` (the valid
    actions), ``returns (n,)`` (discounted returns-to-go), ``episodes``, ``mean_return``
    (undiscounted, per episode) and ``seconds`` (to play them)."""

    observations: np.ndarray
    actions: np.ndarray
    masks: np.ndarray
    returns: np.ndarray
    episodes: int
    mean_return: float
    seconds: float


def returns_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``G_t = r_t + gamma * G_{t+1}`` over one episode's rewards (``G`` after the last is 0)."""
    out = np.zeros(len(rewards), np.float64)
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


def demonstrations(policy, env, episodes: int, seed: int, gamma: float) -> Demonstrations:
    """``episodes`` episodes of ``policy`` (a :class:`~baselines.policies.Policy`) on
    ``env`` with ``env``'s own settings, the first reset seeded ``seed``."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1 (found {episodes})")
    start = time.perf_counter()
    observations, actions, masks, returns, totals = [], [], [], [], []
    for k in range(episodes):
        obs, info = env.reset(seed=seed if k == 0 else None)
        policy.reset(env)
        rewards, done = [], False
        while not done:
            action = int(policy.predict(obs, info))
            observations.append(obs)
            masks.append(info["action_mask"])
            obs, reward, terminated, truncated, info = env.step(action)
            actions.append(0 if info["invalid_action"] else action)
            rewards.append(reward)
            done = terminated or truncated
        returns.append(returns_to_go(np.array(rewards), gamma))
        totals.append(float(np.sum(rewards)))
    return Demonstrations(np.array(observations, np.float32), np.array(actions, np.int64),
                          np.array(masks, bool), np.concatenate(returns).astype(np.float32),
                          episodes, float(np.mean(totals)), time.perf_counter() - start)


def clone(model, demos: Demonstrations, epochs: int = 100, batch_size: int = 256,
          learning_rate: float = 1e-3, seed: int = 0) -> dict:
    """Fit ``model.policy`` (an SB3 actor-critic policy; MaskablePPO's gets the masks) to
    ``demos``: cross entropy of the demonstrated actions plus the critic's mean squared
    error to the returns-to-go, with an Adam of its own (the algorithm's optimizer stays
    untouched, its moments fresh for training). Returns the fit: the share of the
    demonstrated actions that the policy's most likely valid action matches (on the
    demonstrations, after the fit), the count of each action, the critic's final error."""
    policy = model.policy
    masked = "action_masks" in policy.evaluate_actions.__code__.co_varnames
    obs = torch.as_tensor(demos.observations)
    actions = torch.as_tensor(demos.actions)
    masks = torch.as_tensor(demos.masks)
    returns = torch.as_tensor(demos.returns)
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(policy.parameters(), lr=learning_rate)
    policy.set_training_mode(True)
    for _ in range(epochs):
        for batch in torch.randperm(len(obs), generator=generator).split(batch_size):
            extra = {"action_masks": masks[batch]} if masked else {}
            values, log_prob, _ = policy.evaluate_actions(obs[batch], actions[batch], **extra)
            loss = -log_prob.mean() + torch.nn.functional.mse_loss(values.flatten(),
                                                                   returns[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    policy.set_training_mode(False)
    with torch.no_grad():
        logits = policy.get_distribution(obs).distribution.logits
        if masked:
            logits = logits.masked_fill(~masks, -torch.inf)
        agreement = float((logits.argmax(1) == actions).float().mean())
        value_error = float(torch.nn.functional.mse_loss(policy.predict_values(obs).flatten(),
                                                         returns))
    return {"agreement": agreement, "value_mse": value_error,
            "actions": np.bincount(demos.actions, minlength=masks.shape[1]).tolist()}
