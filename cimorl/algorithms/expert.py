"""Expert-trained PPO variants (CIMORL paper Sec. V): CIMORL-MPPI, CIMORL-TS and MOMAPPO-TS.

The expert (``cimorl.experts``: MOMPPI or MONTS) plans from the privileged ``"state"`` of every
collected frame in the algorithm's ``prepare``; the loss's expert term (Eq. (12), blended by α*
decaying 1 -> 0) pulls the policy toward the expert's Gaussian. YAMLs: ``algo=cimorl_mppi``,
``algo=cimorl_ts``, ``algo=momappo_ts``; ``algo=cimorl_guided`` starts from the scenario's
scripted controller instead (``expert.kind: scripted``, ``expert_schedule: guide``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from omegaconf import MISSING
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from cimorl._utils import scenario_of
from cimorl.algorithms.cimorl import CIMORL, CIMORLConfig
from cimorl.algorithms.config import check_choice, check_range
from cimorl.algorithms.momappo import MOMAPPO, MOMAPPOConfig
from cimorl.algorithms.registry import register
from cimorl.envs.heuristics import ROLES
from cimorl.errors import ConfigError
from cimorl.experts import ExpertPolicy, Planner, ScriptedExpert
from cimorl.experts.factory import make_planner
from cimorl.objectives.ppo_terms import IMITATE, expert_distance, masked_reduce

__all__ = [
    "CIMORLExpert",
    "CIMORLExpertConfig",
    "ExpertConfig",
    "MOMAPPOExpert",
    "MOMAPPOExpertConfig",
]


@dataclass
class ExpertConfig:
    """The expert of an expert-trained algorithm (``algo.expert.*``)."""

    kind: str = MISSING  # mppi (MOMPPI, Alg. 2) | monts (MONTS, Alg. 1) | scripted (the script)
    samples: int = MISSING  # T: MPPI samples / MONTS simulations per state (the paper: 2000)
    horizon: int = MISSING  # D: imagined steps (the paper: 25)
    temperature: float = MISSING  # MPPI: lambda of softmax(-V_max / lambda), deviation units
    branching: int = MISSING  # MONTS: children per node before it is fully expanded
    c: list[float] = MISSING  # MONTS: (c1, c2, c3) of the bonus c1 N(n)^c3 / N(n')^c2
    std_floor: float = MISSING  # smallest expert_scale
    risk: float = MISSING  # p of the risk-sensitive V_max (several groups only; the paper: 0.5)
    max_states: int = MISSING  # imagined states (MPPI) / tree nodes (MONTS) in memory at most
    std: float = 0.1  # scripted: the expert's standard deviation (expert_scale)
    # scripted: how strongly, and which way, the weights bend the script's choice
    # (ResourceHeuristic's `preference`: > 0 a weight is importance, < 0 the Tchebycheff
    # reading; 0: the weight-blind reference script)
    preference: float = 0.0
    # scripted: the smallest weight ratio the script divides by, in (0, 1] (ResourceHeuristic)
    ratio_floor: float = 1e-3
    # scripted, attacker-defender: who rushes (AttackDefendHeuristic's `roles`): index (the
    # reference: the first agents by index, which a shared policy cannot tell apart) or distance
    # (the agents farthest from home among those each one senses: a function of its observation)
    roles: str = "index"
    # expert-only minibatch steps after each update while alpha* < 1 (DAgger on the batch's own
    # states, weighted by 1 - alpha*): the imitation a scripted guide needs (docs/experts.md)
    imitation_steps: int = 0
    # what the expert term imitates: both (mu* and sigma*, Eq. (12)) or mean (mu* only: the
    # policy's sigma is left to PPO and the entropy bonus, not pulled to the expert's spread)
    imitate: str = "both"

    def check(self) -> None:
        """A ``ValueError`` naming the first bad field (called by the algorithm's config: the
        schema builds this dataclass with every field still missing)."""
        check_choice("algo.expert.kind", self.kind, ("mppi", "monts", "scripted"))
        check_range("algo.expert.std", self.std, 0.0, low_open=True)
        check_range("algo.expert.preference", self.preference)
        check_range("algo.expert.ratio_floor", self.ratio_floor, 0.0, 1.0, low_open=True)
        check_choice("algo.expert.roles", self.roles, ROLES)
        check_range("algo.expert.imitation_steps", self.imitation_steps, 0)
        check_choice("algo.expert.imitate", self.imitate, IMITATE)
        check_range("algo.expert.samples", self.samples, 1)
        check_range("algo.expert.horizon", self.horizon, 1)
        check_range("algo.expert.temperature", self.temperature, 0.0, low_open=True)
        check_range("algo.expert.branching", self.branching, 1)
        if len(self.c) != 3:
            raise ValueError(f"algo.expert.c must be [c1, c2, c3], got {list(self.c)}")
        for x in self.c:
            check_range("algo.expert.c", x, 0.0)
        check_range("algo.expert.std_floor", self.std_floor, 0.0)
        check_range("algo.expert.risk", self.risk, 0.0)
        need = self.samples if self.kind == "mppi" else 1 + self.samples * self.horizon
        check_range("algo.expert.max_states", self.max_states, need)


def build_expert(
    config: ExpertConfig, env: EnvBase, modules: dict, archive, gamma: float, owner: str
) -> Planner:
    """The configured expert over ``env``'s scenario and each group's modules."""
    scenario = scenario_of(env)
    if scenario is None:
        raise ConfigError(
            f"algo={owner} plans on a cimorl scenario's pure dynamics; {type(env).__name__} "
            "has none (a PettingZoo env cannot be branched from a state)"
        )
    policies = {g: ExpertPolicy.from_modules(m) for g, m in modules.items()}
    if config.kind == "scripted":
        try:
            return ScriptedExpert(
                scenario,
                policies,
                archive,
                gamma,
                std=config.std,
                max_states=config.max_states,
                preference=config.preference,
                ratio_floor=config.ratio_floor,
                # the reference split is every script's default; another needs one that has it
                roles=None if config.roles == "index" else config.roles,
            )
        except ValueError as err:  # no scripted controller: a config error of algo.expert.kind
            raise ConfigError(f"algo.expert.kind=scripted: {err}") from err
    return make_planner(
        config.kind,
        scenario,
        policies,
        archive,
        samples=config.samples,
        horizon=config.horizon,
        temperature=config.temperature,
        branching=config.branching,
        c=config.c,
        gamma=gamma,
        std_floor=config.std_floor,
        max_states=config.max_states,
        risk=config.risk,
    )


def _check_expert(config: Any) -> None:
    config.expert.check()
    if not config.use_expert:
        raise ValueError(
            f"algo.use_expert must be true for {config.name!r}: it trains with its expert "
            "(use the algorithm without the expert instead)"
        )


class ExpertTrained:
    """Mixin for a PPO variant: build the expert, and annotate every batch in ``prepare``.

    Planning in ``prepare`` rather than in a collector transform means the expert always plans
    with the main process's current networks and the utopia this batch just updated (no frozen
    copy in a collector worker), every frame of the batch is planned in one batched call, and
    evaluation episodes never run it (``docs/experts.md``).
    """

    expert: Planner

    def __init__(self, config: Any, env: EnvBase, *args: Any, **kwargs: Any) -> None:
        super().__init__(config, env, *args, **kwargs)
        c = self.config
        self.expert = build_expert(c.expert, env, self.modules, self.archive, c.gamma, c.name)

    def loss_kwargs(self) -> dict[str, Any]:
        """The base loss options, and what the expert term imitates (``algo.expert.imitate``)."""
        return {**super().loss_kwargs(), "imitate": self.config.expert.imitate}

    def prepare(self, batch: TensorDictBase) -> TensorDictBase:
        """The base algorithm's preparation, then the expert's Gaussian for every frame."""
        super().prepare(batch)
        state = batch.get("state", None)
        if state is None:
            raise ValueError(f"{type(self).__name__}: the batch has no privileged 'state'")
        weights = {g: batch.get(self.losses[g].tensor_keys.weights) for g in self.modules}
        planned = self.expert(state, weights)
        for g, loss in self.losses.items():
            batch.set(loss.tensor_keys.expert_loc, planned[g, "expert_loc"])
            batch.set(loss.tensor_keys.expert_scale, planned[g, "expert_scale"])
        return batch

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """The base update, then ``algo.expert.imitation_steps`` expert-only steps (``loss_imitation``)."""
        row = super().update(batch)
        steps = self.config.expert.imitation_steps
        alpha = float(next(iter(self.losses.values())).alpha)
        if steps and alpha < 1.0:
            row["loss_imitation"] = self.imitate(batch, steps, 1.0 - alpha)
        return row

    def imitate(self, batch: TensorDictBase, steps: int, scale: float = 1.0) -> float:
        """``steps`` minibatch steps of ``scale * expert_coeff * E[||mu* - mu||^2 + ||sigma* -
        sigma||^2]`` (Eq. (12)'s expert term alone; ``algo.expert.imitate=mean``: the first
        norm only) on ``batch``'s frames; the mean loss."""
        c = self.config
        # what the steps read, selected once (indexing every key of the batch per step cost
        # more than the step's optimiser); the actor's loc and scale without sampling an action
        needed: list = []
        parts = {}
        for g, m in self.modules.items():
            tk = self.losses[g].tensor_keys
            in_keys = m.acting.in_keys
            parts[g] = (in_keys, m.encoder, m.actor)
            for key in (*in_keys, tk.expert_loc, tk.expert_scale, tk.agent_mask):
                if key not in needed:
                    needed.append(key)
        data = batch.reshape(-1).select(*needed, strict=False)
        total = 0.0
        for _ in range(steps):
            idx = torch.randint(data.shape[0], (min(c.minibatch_size, data.shape[0]),))
            minibatch = data[idx]
            loss = 0.0
            for g, (in_keys, encoder, actor) in parts.items():
                keys = self.losses[g].tensor_keys
                acted = actor.get_dist_params(
                    encoder(minibatch.select(*in_keys, strict=False).clone(False))
                )
                distance = expert_distance(
                    minibatch[keys.expert_loc],
                    minibatch[keys.expert_scale],
                    acted[g, "loc"],
                    acted[g, "scale"],
                    c.expert.imitate,
                )  # [M, N]
                mask = minibatch.get(keys.agent_mask, None)
                loss = loss + masked_reduce(distance, "mean", mask)
            loss = scale * c.expert_coeff * loss
            self.optimiser.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.param_groups["actor"], c.max_grad_norm)
            self.optimiser.step()
            total += float(loss.detach())
        return total / steps


@dataclass
class CIMORLExpertConfig(CIMORLConfig):
    """CIMORL's options plus the expert's (``use_expert`` must be true)."""

    expert: ExpertConfig = field(default_factory=ExpertConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_expert(self)


@register("cimorl_expert", CIMORLExpertConfig)
class CIMORLExpert(ExpertTrained, CIMORL):
    """CIMORL-MPPI / CIMORL-TS: CIMORL + a privileged expert (``algo.expert.kind``)."""

    config: CIMORLExpertConfig


@dataclass
class MOMAPPOExpertConfig(MOMAPPOConfig):
    """MOMAPPO's options plus the expert's (``use_expert`` must be true)."""

    expert: ExpertConfig = field(default_factory=ExpertConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_expert(self)


@register("momappo_expert", MOMAPPOExpertConfig)
class MOMAPPOExpert(ExpertTrained, MOMAPPO):
    """MOMAPPO-TS (the paper's baseline; ``kind: mppi`` gives MOMAPPO-MPPI)."""

    config: MOMAPPOExpertConfig
