"""How Ray Tune chooses a sweep's trials: a grid over the driver's plans, or Optuna (TPE).

Every Tune trial's config is `{"trial": {"key", "runs", "params", "seed"}}`: `key` names the
trial's MLflow child run, `runs` the plans it executes (platform/sweep/trials.py). A grid trial
runs one plan; an Optuna trial, whose params Optuna samples, runs one plan per seed, resolved
by the driver the moment Optuna suggests the params.
"""

from __future__ import annotations

from typing import Any

from platform.config import Layer
from platform.sweep.spec import SweepSpec
from platform.sweep.trials import TrialPlan, plan_trial, trial_key, write_plan


def plain(v: Any) -> Any:
    """A sampled value as a Python scalar (Optuna and Tune hand out numpy types)."""
    return v.item() if hasattr(v, "item") else v


def grid_space(plans: list[TrialPlan]) -> dict:
    """One grid point per planned trial."""
    from ray import tune

    return {"trial": tune.grid_search([
        {"key": p.key, "runs": [p.key], "params": p.params, "seed": p.seed} for p in plans])}


def _domain(kind: str, v: list) -> Any:
    """A Tune search domain for one sweep param (non-grid searches)."""
    from ray import tune

    if kind in ("choice", "grid"):
        return tune.choice(v)
    if kind == "uniform":
        return tune.uniform(v[0], v[1])
    if kind == "loguniform":
        return tune.loguniform(v[0], v[1])
    return tune.randint(int(v[0]), int(v[1]) + 1)  # int: inclusive bounds


def optuna_space(spec: SweepSpec) -> dict:
    """The params' search domains, as Optuna samples them."""
    return {"params": {key: _domain(*next(iter(dist.items()))) for key, dist in spec.params.items()}}


def optuna_searcher(spec: SweepSpec, base_layers: list[Layer], source: str, sweep_dir: Any) -> Any:
    """An OptunaSearch whose suggestions arrive resolved (one plan per seed) and which sees
    each trial's final metric only."""
    from ray.tune.search.optuna import OptunaSearch

    class PlanningOptunaSearch(OptunaSearch):
        """See optuna_searcher."""

        def suggest(self, trial_id: str) -> dict | None:
            """Optuna's params, resolved by the driver into this trial's plans."""
            suggested = super().suggest(trial_id)
            if not isinstance(suggested, dict):
                return suggested  # FINISHED or None: Tune's own signals
            params = {k: plain(v) for k, v in suggested["params"].items()}
            plans = [plan_trial(spec, base_layers, source, params, seed) for seed in spec.search.seeds]
            for plan in plans:
                write_plan(sweep_dir, plan)
            # `params` replaces the search domains Tune merges the suggestion into
            return {"params": params, "trial": {"key": f"{trial_key(params, -1)}_{trial_id}",
                                                "runs": [p.key for p in plans], "params": params, "seed": -1}}

        def on_trial_result(self, trial_id: str, result: dict) -> None:
            """Intermediate reports are training curves without the eval metric (and nothing
            here prunes): Optuna learns from the final result only."""
            return None

    # the space reaches it from the Tuner's param_space (optuna_space), as Tune intends
    return PlanningOptunaSearch(metric=spec.metric.name, mode=spec.metric.mode, seed=spec.search.sampler_seed)
