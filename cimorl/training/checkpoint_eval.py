"""Evaluating a checkpoint (what ``cimorl-eval`` runs): metrics JSON and four plots.

The checkpoint's algorithm is rebuilt with :func:`~cimorl.training.checkpoint.load_policy` (no
trainer, logger or collector) and evaluated with the run's own :class:`Evaluator` settings.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs import Compose, TransformedEnv

from cimorl._utils import scenario_of
from cimorl.algorithms import Algorithm
from cimorl.errors import ConfigError
from cimorl.metrics import front_from_returns
from cimorl.training.bounds import ReturnBounds
from cimorl.training.checkpoint import load_checkpoint, load_policy
from cimorl.training.envs import EnvFactory, make_env_factory
from cimorl.training.evaluator import Evaluator
from cimorl.training.report import conditioned_utility, objective_names, to_jsonable
from cimorl.training.validation import validate_device, validate_ref_point

__all__ = ["FILES", "evaluate_checkpoint"]

#: the files written into the output dir, by what they show
FILES = {
    "metrics": "metrics.json",
    "front": "front.png",
    "critic_front": "critic_front.png",
    "normalised_returns": "normalised_returns.png",
    "trajectories": "trajectories.png",
    "weights": "weights.png",
}
#: ``experiment.*`` fields of the run's config an evaluation may override
OVERRIDABLE = (
    "eval_weights",
    "eval_seed",
    "eval_episodes",
    "eval_actions",
    "kmeans_clusters",
    "device",
)


def _stability(algorithm: Any, make_env: Any, cfg: Any) -> dict[str, Any]:
    """The paper's Sec. VI certificate of the policy (:func:`cimorl.stability.certify`), or why not.

    The region (score span, ``x1`` spread) is measured on a deterministic rollout of 2 envs and
    at most 100 steps from the evaluation seed.
    """
    from cimorl.stability import certify, measure_region

    groups = [m for m in algorithm.modules.values() if getattr(m, "weights", None) is not None]
    if not groups:
        return {"skipped": "no weight predictor: the weights are given, nothing to certify"}
    if len(algorithm.modules) > 1:
        return {"skipped": "several teams: the certificate covers one team (docs/stability.md)"}
    modules = groups[0]
    if modules.weights.mode not in ("full", "no_clust"):
        return {"skipped": f"weight mode {modules.weights.mode!r} has no weight dynamics"}
    env = make_env(2, cfg.experiment.eval_seed)
    if getattr(scenario_of(env), "pd", None) is None:
        return {"skipped": "the env has no cimorl scenario with PD dynamics (wrapped PettingZoo)"}
    region = measure_region(modules, env, steps=min(int(cfg.env.max_steps), 100))
    return certify(modules, env, region=region).summary()


def evaluate_checkpoint(
    path: Path | str,
    out_dir: Path | str,
    *,
    ref_point: list[float] | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """Evaluate a checkpoint; write ``metrics.json`` and the plots of :data:`FILES` to ``out_dir``.

    The paper's protocol, with the run's own normalisation bounds (``bounds.json``: 0 is the
    uniform-random policy, 1 the scenario's best), so the figures compare with the run's
    ``metrics.json``: one deterministic episode per evaluation weight ``w*`` with the weights
    fixed (the rollout front, undiscounted), and the critic's front ``V_φ`` over all of ``w*``
    pruned by k-means (discounted, normalised with the discounted bounds). The trajectory and
    weight plots come from one more episode (one env, seeded), acted by the algorithm's own
    policy: CIMORL's weight predictor chooses the weights, MOMAPPO draws them from its fixed set.

    Args:
        path: a ``checkpoint.pt`` written by ``cimorl-train``.
        out_dir: output dir (created).
        ref_point: ``[K]`` hypervolume reference point in normalised units (default 0: the
            random policy).
        **overrides: ``experiment.*`` fields of the run's config (:data:`OVERRIDABLE`), e.g.
            ``eval_weights=64``, ``eval_seed=3``, ``device="cpu"``. Another ``eval_seed`` keeps
            the run's bounds (they were measured from the run's starts).

    Returns:
        What ``metrics.json`` holds: ``checkpoint, algo, env, seed, frames, iterations,
        eval_seed, eval_actions, objectives [K], weights [W, K], returns [W, K] (raw),
        returns_discounted, bounds`` (the normalisation), ``rollouts`` and ``critic`` (the
        :func:`~cimorl.metrics.pareto_metrics` of each front on the normalised scale, reference
        point included; ``critic`` is ``None`` for envs without a batched reset),
        ``normalised_returns`` ``[W, K]``, ``episode`` (seed, steps, team return, where the
        plotted weights come from) and ``files`` (name -> path, ``None`` for a plot that could
        not be drawn).

    Raises:
        ConfigError: a missing or foreign checkpoint, an unknown override, a device this machine
            lacks, a reference point that is not ``1`` or ``K`` finite numbers.

    Examples:
        >>> result = evaluate_checkpoint("run/checkpoint.pt", "eval", eval_seed=3)  # doctest: +SKIP
        >>> result["rollouts"]["hypervolume"], result["critic"]["hypervolume"]  # doctest: +SKIP
    """
    from cimorl.plots import plot_front, plot_normalised_returns

    path, out = Path(path), Path(out_dir)
    state = load_checkpoint(path)
    cfg = OmegaConf.create(state["config"])
    for key, value in overrides.items():
        if key not in OVERRIDABLE:
            raise ConfigError(f"unknown evaluation option {key!r}; options: {list(OVERRIDABLE)}")
        cfg.experiment[key] = value
    x = cfg.experiment
    actions = x.get("eval_actions", "mean")  # checkpoints from before the option: the mean
    try:
        validate_device(x.device, "device")
    except ConfigError as err:
        if "device" in overrides:
            raise
        raise ConfigError(
            f"{err} (the run's experiment.device: override it with device=)"
        ) from None
    bounds = ReturnBounds.from_dict(state["run"]["bounds"])  # [K] each: K before any build
    ref_point = validate_ref_point(ref_point, len(bounds.low), where="ref_point")
    make_env = make_env_factory(cfg.env, x.device)
    algorithm = load_policy(state, make_env(1, x.eval_seed), device=x.device)
    if not 1 <= x.eval_weights <= algorithm.archive.weights.shape[0]:
        raise ConfigError(
            f"eval_weights ({x.eval_weights}) must lie in 1..{algorithm.archive.weights.shape[0]} "
            "(the evaluation weights are the first points of w*)"
        )
    evaluator = Evaluator(
        make_env,
        algorithm.archive.weights[: x.eval_weights].clone(),
        bounds,
        max_steps=cfg.env.max_steps,
        seed=x.eval_seed,
        episodes=x.eval_episodes,
        kmeans_clusters=x.kmeans_clusters,
        rho=cfg.algo.rho,
        gamma=cfg.algo.gamma,
        ref_point=ref_point if ref_point is not None else x.ref_point,
        cluster_seed=cfg.seed,
        actions=actions,
    )
    ev = evaluator.evaluate(
        algorithm, iteration=state["run"]["iteration"], frames=state["run"]["frames"]
    )
    # as training reports it: the utility of what the policy does at each weight it is given
    ev["metrics"]["expected_utility_conditioned"] = conditioned_utility(
        ev["normalised_returns"], evaluator.weights.cpu().numpy(), evaluator.rho
    )
    out.mkdir(parents=True, exist_ok=True)
    stability = _stability(algorithm, make_env, cfg)
    episode, files = _episode_plots(algorithm, make_env, cfg, out)
    weights = evaluator.weights.cpu().numpy()
    returns = np.asarray(ev["returns"])  # [W, K]
    names = objective_names(make_env(1, x.eval_seed), returns.shape[1])
    title = f"{cfg.algo.name} on {cfg.env.name}"
    fronts = {"rollouts, w fixed per w*": bounds.normalise(front_from_returns(returns))}
    files["front"] = plot_front(
        fronts, out / FILES["front"], objective_names=names, title=f"{title}: normalised returns"
    )
    if "critic_front" in ev:
        discounted = {
            "rollouts, discounted": bounds.normalise(
                front_from_returns(np.asarray(ev["returns_discounted"])), discounted=True
            ),
            "critic V_φ over w*, k-means": bounds.normalise(
                np.asarray(ev["critic_front"]), discounted=True
            ),
        }
        files["critic_front"] = plot_front(
            discounted,
            out / FILES["critic_front"],
            objective_names=names,
            title=f"{title}: discounted (γ={bounds.gamma}), normalised",
        )
    files["normalised_returns"] = plot_normalised_returns(
        {cfg.algo.name: returns},
        out / FILES["normalised_returns"],
        names,
        bounds=bounds.pair(),
        title=title,
    )
    result = {
        "checkpoint": str(path.resolve()),
        "algo": cfg.algo.name,
        "env": cfg.env.name,
        "seed": cfg.seed,
        "frames": state["run"]["frames"],
        "iterations": state["run"]["iteration"],
        "eval_seed": x.eval_seed,
        "eval_actions": actions,
        "objectives": names,
        "weights": weights,
        "returns": returns,
        "returns_discounted": ev["returns_discounted"],
        "bounds": bounds.to_dict(),
        "rollouts": ev["metrics"],
        "critic": ev.get("critic_metrics"),
        "normalised_returns": ev["normalised_returns"],
        "episode": episode,
        "stability": stability,
        "files": {k: None if v is None else str(v) for k, v in files.items()},
    }
    result["files"]["metrics"] = str(out / FILES["metrics"])
    result = to_jsonable(result)
    (out / FILES["metrics"]).write_text(json.dumps(result, indent=2))
    return result


def _plot_regions(env: Any, state: TensorDictBase) -> list[dict[str, Any]]:
    """The scenario's regions (``Scenario.regions``); each team's home in the team's colour."""
    scenario = scenario_of(env)
    if scenario is None:
        return []
    return [
        {**region, "color": f"C{i}"} if region.get("kind") == "home" else region
        for i, region in enumerate(scenario.regions(state))
    ]


@torch.no_grad()
def _episode_plots(
    algorithm: Algorithm, make_env: EnvFactory, cfg: Any, out: Path
) -> tuple[dict[str, Any], dict[str, Path | None]]:
    """One deterministic episode of the acting policy: ``trajectories.png`` and ``weights.png``."""
    from cimorl.plots import plot_trajectories, plot_weight_trajectories

    seed = cfg.experiment.eval_seed
    base = make_env(1, seed)
    env = TransformedEnv(base, Compose(*[t.clone() for t in algorithm.transforms]))
    with set_interaction_type(InteractionType.DETERMINISTIC):
        td = env.rollout(cfg.env.max_steps, algorithm.policy, break_when_any_done=True)[0]  # [T]
    groups = list(algorithm.modules)
    names = objective_names(base, algorithm.num_objectives)
    rewards = torch.cat([td["next", g, "reward"] for g in groups], -2)  # [T, N, K]
    learnt = all((g, "concentration") in td.keys(True) for g in groups)
    key = "concentration" if learnt else "weights"
    episode = {
        "seed": seed,
        "steps": td.shape[0],
        "team_return": rewards.sum(0).mean(0),
        "weights_source": (
            "concentration of the weight predictor (its mean weights)"
            if learnt
            else "fixed weights: this algorithm has no weight predictor"
        ),
    }
    teams = None
    if len(groups) > 1:  # teams are the coalitions to draw (a policy shared by the teams)
        teams = torch.cat([torch.full((td[g, key].shape[-2],), i) for i, g in enumerate(groups)])
    files: dict[str, Path | None] = {
        "weights": plot_weight_trajectories(
            torch.cat([td[g, key] for g in groups], -2),
            out / FILES["weights"],
            names,
            groups=teams,
            group_name="team",
        )
    }
    files["trajectories"] = None
    state = td.get("state", None)
    if isinstance(state, TensorDictBase) and "pos" in state.keys():
        pos = torch.cat([state["pos"], td["next", "state", "pos"][-1:]])  # [T + 1, (teams,) n, d]
        teams = (
            torch.arange(pos.shape[1]).repeat_interleave(pos.shape[2]) if pos.ndim == 4 else None
        )
        files["trajectories"] = plot_trajectories(
            pos.reshape(pos.shape[0], -1, pos.shape[-1]),
            out / FILES["trajectories"],
            _plot_regions(base, state[0]),
            groups=teams,
            title=f"{cfg.algo.name} on {cfg.env.name}: one episode (seed {seed})",
        )
    else:
        episode["trajectories"] = "skipped: the env has no state with agent positions"
    env.close()
    return episode, files
