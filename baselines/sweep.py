"""Hyper-parameter sweeps and multi-seed training on Ray Tune (the ``[distributed]`` extra).

Each Ray Tune trial is one :func:`baselines.agents.train` run in its own process (one CPU
each), ranked by its last validation return. A local Ray is started for the sweep (and
shut down after it) unless Ray is already initialised; ``address`` joins an existing
cluster (``"auto"`` or ``"ray://host:10001"``), whose nodes need this package and the
scenario at the same path.
"""

from __future__ import annotations

from pathlib import Path

from baselines._ray import import_ray, ray_session
from baselines.agents import TrainConfig, train

__all__ = ["search_space", "sweep"]


def search_space(algo: str) -> dict:
    """The sampled hyper-parameters: learning rate and discount for every algorithm, the
    entropy bonus for the policy-gradient ones."""
    from ray import tune

    space = {"learning_rate": tune.loguniform(1e-4, 1e-3), "gamma": tune.uniform(0.9, 0.999)}
    if algo != "dqn":
        space["ent_coef"] = tune.loguniform(1e-4, 3e-2)
    return space


def sweep(algo: str, scenario: str | Path, timesteps: int, samples: int, out: str | Path,
          seeds: tuple[int, ...] | list[int] = (0,), env: dict | None = None,
          address: str | None = None, hyperparameters: dict | None = None) -> list[dict]:
    """``samples`` hyper-parameter sets x ``seeds``, one training run each; their results
    best first (``trial``, ``hyperparameters``, ``seed``, ``validation_return``,
    ``model``). ``hyperparameters``: fixed keyword arguments added to every sampled set."""
    import_ray("sweeps")
    from ray import tune

    from wsl_gym.envs.assets import resolve_scenario

    root = str(resolve_scenario(scenario).resolve())  # trials run in other directories
    out = Path(out).resolve()
    env = dict(env or {})
    fixed = dict(hyperparameters or {})

    def trainable(params: dict) -> None:
        params = dict(params)
        seed = params.pop("seed")
        config = TrainConfig(algo=algo, scenario=root, timesteps=timesteps, seed=seed,
                             n_envs=1, threads=1, env=env, eval_every=timesteps,
                             hyperparameters={**fixed, **params})
        name = f"{tune.get_context().get_trial_id()}"
        record = train(config, out / name, progress=False)
        tune.report({"validation_return": record["evaluations"][-1]["mean_return"],
                     "model": str(out / f"{name}.zip")})

    with ray_session("sweeps", address):
        grid = tune.Tuner(
            tune.with_resources(trainable, {"cpu": 1}),
            param_space={**search_space(algo), "seed": tune.grid_search(list(seeds))},
            tune_config=tune.TuneConfig(num_samples=samples, metric="validation_return",
                                        mode="max"),
            run_config=tune.RunConfig(name="sweep", storage_path=str(out / "ray"), verbose=0),
        ).fit()
    results = []
    for result in grid:
        if result.error is not None:
            raise RuntimeError(f"a sweep trial failed: {result.error}") from result.error
        params = dict(result.config)
        results.append({"trial": result.path.rsplit("/", 1)[-1], "seed": params.pop("seed"),
                        "hyperparameters": params,
                        "validation_return": float(result.metrics["validation_return"]),
                        "model": result.metrics["model"]})
    return sorted(results, key=lambda r: -r["validation_return"])
