"""Evaluating a checkpoint or a scripted controller (what ``cimorl-eval`` runs): metrics and plots.

The checkpoint's algorithm is rebuilt with :func:`~cimorl.training.checkpoint.load_policy` (no
trainer, logger or collector) and evaluated with the run's own :class:`Evaluator` settings, on
the final evaluation's starts by default. :func:`evaluate_scripted` evaluates a scenario's
scripted controller (:meth:`Scenario.scripted_policy`) the same way, with no checkpoint. Both
normalise with bounds measured on the evaluation's own starts.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs import Compose, TransformedEnv

from cimorl._utils import scenario_of
from cimorl.envs.opponents import configured_controller
from cimorl.errors import ConfigError
from cimorl.metrics import front_from_returns
from cimorl.objectives import uniform_simplex
from cimorl.training.bounds import ReturnBounds, compute_bounds, scripted_policy
from cimorl.training.checkpoint import load_checkpoint, load_policy
from cimorl.training.envs import EnvFactory, make_env_factory
from cimorl.training.evaluator import Evaluator
from cimorl.training.report import conditioned_utility, objective_names, to_jsonable
from cimorl.training.validation import validate_device, validate_ref_point

__all__ = [
    "FILES",
    "bounds_on_starts",
    "evaluate_checkpoint",
    "evaluate_scripted",
    "evaluation_weights",
    "run_bounds",
]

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
#: what a scripted controller's one-point front means, written beside its metrics
SCRIPTED_NOTE = (
    "the scripted controller ignores the objective weights: every weight gets the same returns, "
    "so its front is one point (the front's and the conditioned expected utility coincide)"
)
#: the same for a controller that reads the weights (``script.preference != 0``)
WEIGHT_AWARE_NOTE = (
    "the scripted controller reads the objective weights: each weight gets its own returns, "
    "so its front is a front of its own (the front's and the conditioned expected utility may differ)"
)


def evaluation_weights(num_objectives: int, count: int, *, seed: int = 0, size: int = 500):
    """``[count, K]``: the first points of ``w*`` as a training run draws it.

    ``w*`` is ``size`` points uniform on the simplex from ``torch.Generator().manual_seed(seed)``
    (a run's ``algo.num_eval_weights`` and ``experiment.weights_seed``), so a scripted
    evaluation uses the weights of a run with those settings.
    """
    if not 1 <= count <= size:
        raise ConfigError(f"eval_weights ({count}) must lie in 1..{size} (the first points of w*)")
    gen = torch.Generator().manual_seed(seed)
    return uniform_simplex(size, num_objectives, gen)[:count].clone()


def run_bounds(
    state: dict[str, Any], saved: Any, seed: int, weights: int, episodes: int
) -> ReturnBounds | None:
    """The checkpoint's bounds measured on these starts, if it has them (else ``None``).

    A run measures its bounds on ``eval_seed`` with ``W x episodes`` envs: the curves' on
    ``eval_episodes``, the final evaluation's on ``final_eval_episodes`` (older checkpoints: the
    former only). ``state`` is the checkpoint, ``saved`` its config (``state["config"]`` as an
    OmegaConf), ``seed``/``weights``/``episodes`` the starts asked for.
    """
    x, run = saved.experiment, state["run"]
    if (seed, weights) != (x.eval_seed, x.eval_weights):
        return None
    if "final_bounds" in run and episodes == run.get("final_eval_episodes"):
        return ReturnBounds.from_dict(run["final_bounds"])
    if episodes == x.eval_episodes:
        return ReturnBounds.from_dict(run["bounds"])
    return None


def bounds_on_starts(
    state: dict[str, Any],
    saved: Any,
    make_env: Any,
    seed: int,
    weights: int,
    episodes: int,
    *,
    same_env: bool = True,
) -> tuple[ReturnBounds, bool]:
    """The bounds of ``weights x episodes`` starts from ``seed``: the run's own when it measured
    them (:func:`run_bounds`) on the same env (``same_env``), else the random and scripted levels
    measured here (:func:`~cimorl.training.bounds.compute_bounds` on ``make_env``); and whether
    they are the run's."""
    bounds = run_bounds(state, saved, seed, weights, episodes) if same_env else None
    if bounds is not None:
        return bounds, True
    measured = compute_bounds(
        make_env,
        max_steps=saved.env.max_steps,
        seed=seed,
        episodes=episodes,
        gamma=saved.algo.gamma,
        copies=weights,
    )
    return measured, False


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
    reference = getattr(modules.networks.head, "reference", "absolute")
    if reference != "absolute":  # model=relative (the guided recipes): not Theorem 2's loop
        return {
            "skipped": f"the policy's action reference is {reference!r}: the certificate covers "
            "an absolute position reference (docs/stability.md)"
        }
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
    plots: bool = True,
    env_options: Mapping[str, Any] | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """Evaluate a checkpoint; write ``metrics.json`` and the plots of :data:`FILES` to ``out_dir``.

    The paper's protocol, on the starts of the run's final evaluation
    (``experiment.final_eval_episodes`` per weight) with the run's bounds of those starts
    (``final_bounds.json``: 0 is the uniform-random policy, 1 the scenario's upper bound), so the
    figures compare with the run's ``metrics.json`` summary; other starts (``eval_seed``,
    ``eval_weights``, ``eval_episodes``) get bounds measured on them. Deterministic episodes
    per evaluation weight ``w*`` with the weights fixed (the rollout front, undiscounted), and
    the critic's front ``V_φ`` over all of ``w*`` pruned by k-means (discounted, normalised with
    the discounted bounds). The trajectory and
    weight plots come from one more episode (one env, seeded), acted by the algorithm's own
    policy: CIMORL's weight predictor chooses the weights, MOMAPPO draws them from its fixed set.

    Args:
        path: a ``checkpoint.pt`` written by ``cimorl-train``.
        out_dir: output dir (created).
        ref_point: ``[K]`` hypervolume reference point in normalised units (default 0: the
            random policy).
        plots: ``False`` writes ``metrics.json`` only (every ``files`` entry ``None``): the
            figures are most of a small evaluation's time.
        env_options: scenario options set over the run's ``env.options`` for this evaluation,
            e.g. ``{"keep_range": 0.9}`` (the resource vehicles' link guard on a policy trained
            without it); the random and scripted levels are then measured on that env.
        **overrides: ``experiment.*`` fields of the run's config (:data:`OVERRIDABLE`), e.g.
            ``eval_weights=64``, ``eval_seed=3``, ``eval_episodes=4``, ``device="cpu"``.

    Returns:
        What ``metrics.json`` holds: ``checkpoint, algo, env, seed, frames, iterations, policy,
        eval_seed, eval_episodes, eval_actions, objectives [K], weights [W, K], returns [W, K]
        (raw), returns_discounted, bounds`` (the normalisation) and ``bounds_source`` (the run's
        or measured here), ``rollouts`` and ``critic`` (the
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

    if env_options is not None and not isinstance(env_options, Mapping):
        raise ConfigError(
            "env_options must be a mapping of scenario options (e.g. env_options={keep_range: "
            f"0.9}}) or null, got {env_options!r}"
        )
    path, out = Path(path), Path(out_dir)
    state = load_checkpoint(path)
    saved = OmegaConf.create(state["config"])
    cfg = saved.copy()
    # the final evaluation's starts by default (older checkpoints: the evaluations')
    cfg.experiment.eval_episodes = saved.experiment.get(
        "final_eval_episodes", saved.experiment.eval_episodes
    )
    for key, value in overrides.items():
        if key not in OVERRIDABLE:
            raise ConfigError(f"unknown evaluation option {key!r}; options: {list(OVERRIDABLE)}")
        cfg.experiment[key] = value
    if env_options:
        options = OmegaConf.to_container(cfg.env.get("options") or OmegaConf.create({}))
        cfg.env.options = {**options, **dict(env_options)}
    x = cfg.experiment
    if x.eval_episodes < 1:
        raise ConfigError(f"eval_episodes must be >= 1 (starts per weight), got {x.eval_episodes}")
    actions = x.get("eval_actions", "mean")  # checkpoints from before the option: the mean
    try:
        validate_device(x.device, "device")
    except ConfigError as err:
        if "device" in overrides:
            raise
        raise ConfigError(
            f"{err} (the run's experiment.device: override it with device=)"
        ) from None
    saved_bounds = ReturnBounds.from_dict(state["run"]["bounds"])  # [K] each: K before any build
    ref_point = validate_ref_point(ref_point, len(saved_bounds.low), where="ref_point")
    make_env = make_env_factory(cfg.env, x.device)
    try:
        probe = make_env(1, x.eval_seed)
    except (TypeError, ValueError) as err:  # an unknown or bad option of env_options
        raise ConfigError(f"env_options={dict(env_options or {})}: {err}") from None
    algorithm = load_policy(state, probe, device=x.device)
    if not 1 <= x.eval_weights <= algorithm.archive.weights.shape[0]:
        raise ConfigError(
            f"eval_weights ({x.eval_weights}) must lie in 1..{algorithm.archive.weights.shape[0]} "
            "(the evaluation weights are the first points of w*)"
        )
    bounds, the_runs = bounds_on_starts(  # the run's own config: what it measured on
        state,
        saved,
        make_env,
        x.eval_seed,
        x.eval_weights,
        x.eval_episodes,
        same_env=not env_options,
    )
    bounds_source = (
        "the run's, measured on the same starts"
        if the_runs
        else "measured on this evaluation's starts (other than the run's)"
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
    episode, files = _episode_plots(
        algorithm.policy,
        algorithm.transforms,
        make_env,
        seed=x.eval_seed,
        max_steps=cfg.env.max_steps,
        num_objectives=algorithm.num_objectives,
        title=f"{cfg.algo.name} on {cfg.env.name}",
        out=out,
        plots=plots,
    )
    weights = evaluator.weights.cpu().numpy()
    returns = np.asarray(ev["returns"])  # [W, K]
    names = objective_names(make_env(1, x.eval_seed), returns.shape[1])
    title = f"{cfg.algo.name} on {cfg.env.name}"
    fronts = {"rollouts, w fixed per w*": bounds.normalise(front_from_returns(returns))}
    files.update(front=None, critic_front=None, normalised_returns=None)
    if plots:
        files["front"] = plot_front(
            fronts,
            out / FILES["front"],
            objective_names=names,
            title=f"{title}: normalised returns",
        )
    if plots and "critic_front" in ev:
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
    if plots:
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
        "policy": "checkpoint",
        "env_options": dict(env_options or {}),
        "eval_seed": x.eval_seed,
        "eval_episodes": x.eval_episodes,
        "eval_actions": actions,
        "objectives": names,
        "weights": weights,
        "returns": returns,
        "returns_discounted": ev["returns_discounted"],
        "bounds": bounds.to_dict(),
        "bounds_source": bounds_source,
        "rollouts": ev["metrics"],
        "critic": ev.get("critic_metrics"),
        "normalised_returns": ev["normalised_returns"],
        "episode": episode,
        "stability": stability,
        "files": {k: None if v is None else str(v) for k, v in files.items()},
    }
    return _write_metrics(out, result)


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
    policy: Any,
    transforms: list[Any],
    make_env: EnvFactory,
    *,
    seed: int,
    max_steps: int,
    num_objectives: int,
    title: str,
    out: Path,
    plots: bool = True,
) -> tuple[dict[str, Any], dict[str, Path | None]]:
    """One deterministic episode of the acting policy: ``trajectories.png`` and ``weights.png``.

    ``weights.png`` is drawn where the episode carries weights (``concentration`` of a weight
    predictor, else ``weights``); a policy with none (a scripted controller) gets ``None``.
    With ``plots=False`` the episode is summarised and nothing is drawn.
    """
    from cimorl.plots import plot_trajectories, plot_weight_trajectories

    base = make_env(1, seed)
    env = TransformedEnv(base, Compose(*[t.clone() for t in transforms]))
    with set_interaction_type(InteractionType.DETERMINISTIC):
        td = env.rollout(max_steps, policy, break_when_any_done=True)[0]  # [T]
    groups = list(env.full_action_spec.keys())
    names = objective_names(base, num_objectives)
    rewards = torch.cat([td["next", g, "reward"] for g in groups], -2)  # [T, N, K]
    keys = td.keys(True)
    learnt = all((g, "concentration") in keys for g in groups)
    key = "concentration" if learnt else "weights"
    episode = {"seed": seed, "steps": td.shape[0], "team_return": rewards.sum(0).mean(0)}
    files: dict[str, Path | None] = {"weights": None}
    if all((g, key) in keys for g in groups):
        episode["weights_source"] = (
            "concentration of the weight predictor (its mean weights)"
            if learnt
            else "fixed weights: this algorithm has no weight predictor"
        )
        teams = None
        if len(groups) > 1:  # teams are the coalitions to draw (a policy shared by the teams)
            teams = torch.cat(
                [torch.full((td[g, key].shape[-2],), i) for i, g in enumerate(groups)]
            )
        if plots:
            files["weights"] = plot_weight_trajectories(
                torch.cat([td[g, key] for g in groups], -2),
                out / FILES["weights"],
                names,
                groups=teams,
                group_name="team",
            )
    else:
        episode["weights_source"] = "none: the policy acts without objective weights"
    files["trajectories"] = None
    state = td.get("state", None)
    if isinstance(state, TensorDictBase) and "pos" in state.keys():
        pos = torch.cat([state["pos"], td["next", "state", "pos"][-1:]])  # [T + 1, (teams,) n, d]
        teams = (
            torch.arange(pos.shape[1]).repeat_interleave(pos.shape[2]) if pos.ndim == 4 else None
        )
        if plots:
            files["trajectories"] = plot_trajectories(
                pos.reshape(pos.shape[0], -1, pos.shape[-1]),
                out / FILES["trajectories"],
                _plot_regions(base, state[0]),
                groups=teams,
                title=f"{title}: one episode (seed {seed})",
            )
    else:
        episode["trajectories"] = "skipped: the env has no state with agent positions"
    env.close()
    return episode, files


def evaluate_scripted(
    env: Any,
    out_dir: Path | str,
    *,
    eval_weights: int = 32,
    episodes: int = 16,
    seed: int = 12345,
    weights_seed: int = 0,
    num_eval_weights: int = 500,
    gamma: float = 0.99,
    rho: float = 0.01,
    ref_point: list[float] | None = None,
    device: str = "cpu",
    plots: bool = True,
    script: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Evaluate the scripted controller of ``env``'s scenario; write ``metrics.json`` and plots.

    The checkpoint protocol of :func:`evaluate_checkpoint` without a checkpoint: ``episodes``
    starts per weight for each of the first ``eval_weights`` points of ``w*``
    (:func:`evaluation_weights` from ``weights_seed``), returns normalised with
    :func:`~cimorl.training.bounds.compute_bounds` on the same starts (0: random, 1: upper
    bound). The reference controller ignores the weights, so its front is one point
    (:data:`SCRIPTED_NOTE`, written as ``note``); ``script`` options that make it read them
    (``ResourceHeuristic``'s ``preference``) give a front (:data:`WEIGHT_AWARE_NOTE`). There is
    no critic front and no weight plot.

    Args:
        env: an env config as ``cimorl-train`` takes it (``_target_``, ``max_steps``,
            ``options``, ``name``).
        out_dir: output dir (created).
        eval_weights, episodes, seed: the evaluation weights, starts per weight, env seed.
        weights_seed, num_eval_weights: how ``w*`` is drawn (a run's ``experiment.weights_seed``
            and ``algo.num_eval_weights``).
        plots: ``False`` writes ``metrics.json`` only (as :func:`evaluate_checkpoint`).
        gamma, rho: the discount of the discounted returns, the utility's augmentation.
        ref_point: ``[K]`` hypervolume reference in normalised units (default 0: random).
        device: where the env runs.
        script: the controller's constructor arguments to override (``{"preference": 0.5,
            "ratio_floor": 1.0}`` for the resource scenario's weight-aware script); the others
            keep the scenario's values. The bounds' ``scripted`` level stays the reference
            controller's.

    Raises:
        ConfigError: a scenario without a scripted controller, a ``script`` option the
            controller does not take or refuses, a bad count or reference point, a device this
            machine lacks.
    """
    from cimorl.plots import plot_front, plot_normalised_returns

    out = Path(out_dir)
    validate_device(device, "device")
    if episodes < 1:
        raise ConfigError(f"episodes must be >= 1 (starts per weight), got {episodes}")
    env_cfg = OmegaConf.create(OmegaConf.to_container(OmegaConf.create(env), resolve=True))
    name = env_cfg.get("name", env_cfg.get("_target_"))
    make_env = make_env_factory(env_cfg, device)
    probe = make_env(1, seed)
    policy = scripted_policy(probe)
    if policy is None:
        raise ConfigError(
            f"env {name!r} ({env_cfg.get('_target_')}) has no scripted controller "
            "(Scenario.scripted_policy): policy=scripted needs a cimorl scenario that ships one, "
            "e.g. env=resource or env=attack_defend"
        )
    script = dict(script or {})
    try:
        policy = configured_controller(policy, script)
    except ValueError as err:
        raise ConfigError(f"script: {err}") from None
    weight_aware = bool(getattr(policy, "weight_aware", False))
    k = next(iter(probe.full_reward_spec.values(True, True))).shape[-1]
    ref_point = validate_ref_point(ref_point, k, where="ref_point")
    weights = evaluation_weights(k, eval_weights, seed=weights_seed, size=num_eval_weights)
    max_steps = int(env_cfg.max_steps)
    bounds = compute_bounds(
        make_env,
        max_steps=max_steps,
        seed=seed,
        episodes=episodes,
        gamma=gamma,
        copies=eval_weights,
    )
    evaluator = Evaluator(
        make_env,
        weights.to(device),
        bounds,
        max_steps=max_steps,
        seed=seed,
        episodes=episodes,
        rho=rho,
        gamma=gamma,
        ref_point=ref_point,
    )
    ev = evaluator.evaluate_module(policy)
    w = weights.numpy()
    ev["metrics"]["expected_utility_conditioned"] = conditioned_utility(
        ev["normalised_returns"], w, rho
    )
    out.mkdir(parents=True, exist_ok=True)
    label = ", ".join(f"{k}={v}" for k, v in script.items())
    title = f"scripted ({label}) on {name}" if label else f"scripted on {name}"
    episode, files = _episode_plots(
        policy,
        [],
        make_env,
        seed=seed,
        max_steps=max_steps,
        num_objectives=k,
        title=title,
        out=out,
        plots=plots,
    )
    returns = np.asarray(ev["returns"])  # [W, K], every row the same unless weight-aware
    names = objective_names(probe, k)
    files.update(front=None, critic_front=None, normalised_returns=None)  # no critic front
    if plots:
        point = bounds.normalise(front_from_returns(returns))
        what = "its front over w" if weight_aware else "one point: it ignores w"
        files["front"] = plot_front(
            {f"scripted controller ({what})": point},
            out / FILES["front"],
            objective_names=names,
            title=f"{title}: normalised returns",
        )
        files["normalised_returns"] = plot_normalised_returns(
            {"scripted": returns},
            out / FILES["normalised_returns"],
            names,
            bounds=bounds.pair(),
            title=title,
        )
    result = {
        "policy": "scripted",
        "algo": "scripted",
        "controller": type(policy).__name__,
        "script": script,
        "env": name,
        "note": WEIGHT_AWARE_NOTE if weight_aware else SCRIPTED_NOTE,
        "eval_seed": seed,
        "eval_episodes": episodes,
        "eval_actions": "mean",  # a scripted controller is deterministic
        "weights_seed": weights_seed,
        "objectives": names,
        "weights": w,
        "returns": returns,
        "returns_discounted": ev["returns_discounted"],
        "bounds": bounds.to_dict(),
        "bounds_source": "measured on this evaluation's starts",
        "rollouts": ev["metrics"],
        "critic": None,
        "normalised_returns": ev["normalised_returns"],
        "episode": episode,
        "files": {k: None if v is None else str(v) for k, v in files.items()},
    }
    return _write_metrics(out, result)


def _write_metrics(out: Path, result: dict[str, Any]) -> dict[str, Any]:
    """``result`` (with its own path under ``files``) as ``out/metrics.json``; the JSON-able dict."""
    result["files"]["metrics"] = str(out / FILES["metrics"])
    result = to_jsonable(result)
    (out / FILES["metrics"]).write_text(json.dumps(result, indent=2))
    return result
