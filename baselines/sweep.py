"""Hyper-parameter sweeps and multi-seed training on Ray Tune (the ``[distributed]`` extra).

Each Ray Tune trial is one :func:`baselines.agents.train` run in its own process (one CPU
each): every sampled hyper-parameter set is trained with every seed, and the sets are
ranked by their last validation return averaged over the seeds. A local Ray is started
for the sweep (and shut down after it) unless Ray is already initialised; ``address``
joins an existing cluster (``"auto"`` or ``"ray://host:10001"``), whose nodes need this
package and the scenario at the same path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from baselines._ray import import_ray, ray_session
from baselines.agents import TrainConfig, train

__all__ = ["sample_sets", "search_space", "sweep"]


def search_space(algo: str) -> dict:
    """The sampled hyper-parameters: learning rate and discount for every algorithm, the
    entropy bonus for the policy-gradient ones."""
    from ray import tune

    space = {"learning_rate": tune.loguniform(1e-4, 1e-3), "gamma": tune.uniform(0.9, 0.999)}
    if algo != "dqn":
        space["ent_coef"] = tune.loguniform(1e-4, 3e-2)
    return space


def sample_sets(algo: str, samples: int, seed: int = 0) -> list[dict]:
    """``samples`` hyper-parameter sets drawn from :func:`search_space` (seeded: the same
    sets every time), each then trained with every seed of a sweep."""
    rng = np.random.default_rng(seed)
    return [{name: float(domain.sample(random_state=rng))
             for name, domain in search_space(algo).items()} for _ in range(samples)]


def sweep(algo: str, scenario: str | Path, timesteps: int, samples: int, out: str | Path,
          seeds: tuple[int, ...] | list[int] = (0,), env: dict | None = None,
          address: str | None = None, hyperparameters: dict | None = None) -> list[dict]:
    """``samples`` hyper-parameter sets x ``seeds``, one training run each (every set
    trained with every seed); their results, the set of best mean validation return over
    the seeds first (``trial``, ``set``, ``hyperparameters``, ``seed``,
    ``validation_return``, ``set_mean_return``, ``model``). ``hyperparameters``: fixed
    keyword arguments added to every sampled set."""
    import_ray("sweeps")
    from ray import tune

    from wsl_gym.envs.assets import resolve_scenario

    root = str(resolve_scenario(scenario).resolve())  # trials run in other directories
    out = Path(out).resolve()
    env = dict(env or {})
    fixed = dict(hyperparameters or {})
    sets = sample_sets(algo, samples)

    def trainable(params: dict) -> None:
        config = TrainConfig(algo=algo, scenario=root, timesteps=timesteps,
                             seed=params["seed"], n_envs=1, threads=1, env=env,
                             eval_every=timesteps,
                             hyperparameters={**fixed, **sets[params["set"]]})
        name = f"{tune.get_context().get_trial_id()}"
        record = train(config, out / name, progress=False)
        tune.report({"validation_return": record["evaluations"][-1]["mean_return"],
                     "model": str(out / f"{name}.zip")})

    with ray_session("sweeps", address):
        grid = tune.Tuner(
            tune.with_resources(trainable, {"cpu": 1}),
            param_space={"set": tune.grid_search(list(range(samples))),
                         "seed": tune.grid_search(list(seeds))},
            # a trial's process trains the next one: its imports and caches are made once
            tune_config=tune.TuneConfig(metric="validation_return", mode="max",
                                        reuse_actors=True),
            run_config=tune.RunConfig(name="sweep", storage_path=str(out / "ray"), verbose=0),
        ).fit()
    results = []
    for result in grid:
        if result.error is not None:
            raise RuntimeError(f"a sweep trial failed: {result.error}") from result.error
        k = int(result.config["set"])
        results.append({"trial": result.path.rsplit("/", 1)[-1], "set": k,
                        "seed": int(result.config["seed"]), "hyperparameters": sets[k],
                        "validation_return": float(result.metrics["validation_return"]),
                        "model": result.metrics["model"]})
    means = {k: float(np.mean([r["validation_return"] for r in results if r["set"] == k]))
             for k in {r["set"] for r in results}}
    for r in results:
        r["set_mean_return"] = means[r["set"]]
    return sorted(results, key=lambda r: (-r["set_mean_return"], r["set"],
                                          -r["validation_return"]))
