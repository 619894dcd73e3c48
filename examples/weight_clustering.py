"""Weight clustering with the opinion-dynamics weight predictor (the setting of the paper's Fig. 2).

``N`` agents, ``K`` objectives, a fully connected communication graph, random initial states and
periodic preference embeddings: agent ``i`` of coalition ``c`` sees

    raw_ik(t) = (1 + cos(2 pi k / K - phi_i - 2 pi t / period)) / 2,    phi_i = 2 pi c / n_groups + jitter_i

min-max normalised over the objectives (as the encoder does), so the coalitions' embeddings rotate
through the objectives with a phase per agent. :class:`~cimorl.modules.OpinionDynamicsWeights`
with its default settings is stepped once per env step. The script writes a PNG with (a) the
concentration trajectories coloured by cluster and (b) the final Dirichlet distributions on the
simplex, and prints the clusters found and the env step at which each cluster's spread (largest
difference of ``x2`` between two of its agents, over all objectives) fell below ``1e-3`` for good.

Run ``python examples/weight_clustering.py --help`` for the options.
"""

from __future__ import annotations

import argparse
import itertools
import math
from pathlib import Path

import torch
from tensordict import TensorDict

from cimorl.modules import OpinionDynamicsWeights

SPREAD_TOL = 1e-3  # a cluster has converged once its spread stays below this
LINK_TOL = 0.05  # two agents are in the same cluster if their final x2 differ by less than this


def periodic_embedding(
    t: float, phase: torch.Tensor, num_objectives: int, period: float
) -> torch.Tensor:
    """Min-max normalised periodic preference embedding ``[N, K]`` at env step ``t``."""
    theta = torch.arange(num_objectives, dtype=phase.dtype) * 2 * math.pi / num_objectives
    raw = 0.5 * (1 + torch.cos(theta - phase[:, None] - 2 * math.pi * t / period))  # [N, K]
    low = raw.min(-1, keepdim=True).values
    high = raw.max(-1, keepdim=True).values
    return (raw - low) / (high - low).clamp_min(1e-12)


def simulate(
    module: OpinionDynamicsWeights,
    phase: torch.Tensor,
    steps: int,
    period: float,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Run ``steps`` env steps from random states; returns the x2 and concentration trajectories.

    Returns:
        ``(x2, concentration)``, each ``[steps + 1, N, K]`` (index 0 is the initial state).
    """
    n, k = phase.shape[0], module.num_objectives
    bound = module.input_gain.detach()
    x1 = torch.zeros(n, k)
    x2 = (2 * torch.rand(n, k, generator=generator) - 1) * bound  # random, inside [-B, B]
    adjacency = ~torch.eye(n, dtype=torch.bool)  # fully connected
    xs, concs = [x2], [module.concentration(x2).detach()]
    with torch.no_grad():
        for t in range(steps):
            agents = TensorDict(
                {
                    "embedding": periodic_embedding(t, phase, k, period),
                    "adjacency": adjacency,
                    "x1": x1,
                    "x2": x2,
                },
                batch_size=[n],
            )
            td = module(TensorDict({"agents": agents}, batch_size=[]))
            x1, x2 = td["next", "agents", "x1"], td["next", "agents", "x2"]
            xs.append(x2)
            concs.append(td["agents", "concentration"])
    return torch.stack(xs), torch.stack(concs)


def find_clusters(x2: torch.Tensor, tol: float = LINK_TOL) -> torch.Tensor:
    """Cluster labels ``[N]``: connected components of ``max_k |x2_ik - x2_jk| < tol``."""
    close = (x2[:, None, :] - x2[None, :, :]).abs().amax(-1) < tol  # [N, N]
    labels = torch.arange(x2.shape[0])
    for _ in range(x2.shape[0]):  # label propagation: min label over the linked agents
        new = torch.where(close, labels[None, :], x2.shape[0]).amin(-1)
        if torch.equal(new, labels):
            break
        labels = new
    return torch.unique(labels, return_inverse=True)[1]


def convergence_steps(x2: torch.Tensor, labels: torch.Tensor) -> list[int | None]:
    """Per cluster, the first env step from which its spread stays below ``SPREAD_TOL``."""
    steps: list[int | None] = []
    for c in range(int(labels.max()) + 1):
        members = x2[:, labels == c]  # [T + 1, n_c, K]
        spread = (members.amax(1) - members.amin(1)).amax(-1)  # [T + 1]
        above = (spread >= SPREAD_TOL).nonzero()
        if len(above) == 0:
            steps.append(0)
        elif int(above.max()) == x2.shape[0] - 1:
            steps.append(None)  # not converged by the end
        else:
            steps.append(int(above.max()) + 1)
    return steps


def cluster_separation(x2: torch.Tensor, labels: torch.Tensor) -> float:
    """Smallest Euclidean distance between two cluster centres (``inf`` for one cluster)."""
    centres = [x2[labels == c].mean(0) for c in range(int(labels.max()) + 1)]
    dists = [float((a - b).norm()) for a, b in itertools.combinations(centres, 2)]
    return min(dists, default=math.inf)


def plot(
    concentration: torch.Tensor,
    labels: torch.Tensor,
    output: Path,
    seed: int,
) -> None:
    """Write the two-panel figure: trajectories per objective, final Dirichlets on the simplex."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, n, k = concentration.shape  # [T + 1, N, K]
    colours = plt.get_cmap("tab10")
    fig, axes = plt.subplots(1, k + 1, figsize=(4 * (k + 1), 3.6))
    for obj in range(k):
        ax = axes[obj]
        for i in range(n):
            ax.plot(concentration[:, i, obj], color=colours(int(labels[i]) % 10), lw=0.8)
        ax.set_title(f"(a) concentration, objective {obj}")
        ax.set_xlabel("env step")
    ax = axes[k]
    corners = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.5, math.sqrt(3) / 2]])
    for c in range(int(labels.max()) + 1):
        alpha = concentration[-1, labels == c].mean(0)
        dist = torch.distributions.Dirichlet(alpha)
        with torch.random.fork_rng():
            torch.manual_seed(seed + c)
            sample = dist.sample((400,))  # [400, K]
        if k == 3:
            xy = sample @ corners
            ax.scatter(xy[:, 0], xy[:, 1], s=3, alpha=0.4, color=colours(c % 10))
            mean_xy = dist.mean @ corners
            ax.scatter(mean_xy[0], mean_xy[1], s=60, marker="*", color=colours(c % 10), ec="k")
        else:
            width = 0.8 / (int(labels.max()) + 1)
            ax.bar(torch.arange(k) + c * width, dist.mean, width=width, color=colours(c % 10))
    if k == 3:
        ax.plot(*torch.cat([corners, corners[:1]]).T, color="k", lw=0.8)
        ax.set_aspect("equal")
        ax.axis("off")
        ax.set_title("(b) final Dirichlet per cluster")
    else:
        ax.set_title("(b) final Dirichlet means per cluster")
    fig.tight_layout()
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=110)
    plt.close(fig)


def run(
    n_agents: int = 20,
    num_objectives: int = 3,
    n_groups: int = 3,
    steps: int = 100,
    period: float = 200.0,
    phase_jitter: float = 0.0,
    seed: int = 0,
    **module_kwargs,
) -> dict:
    """Simulate the example and measure it (no plot, no print). Arguments as in :func:`main`.

    Args:
        n_agents: number of agents ``N``.
        num_objectives: number of objectives ``K``.
        n_groups: number of coalitions.
        steps: number of env steps.
        period: period of the embeddings, in env steps.
        phase_jitter: std of the per-agent phase offset (radians).
        seed: seed of the random initial states and phases.
        **module_kwargs: arguments of :class:`~cimorl.modules.OpinionDynamicsWeights`.

    Returns:
        ``{"n_clusters", "labels", "convergence_steps", "separation",
        "separation_after_convergence", "max_abs_x2", "x2", "concentration"}``; the separations
        are the smallest distance between two cluster centres at the end and over every step
        from the one where all clusters had converged (``None`` if one never did).
    """
    generator = torch.Generator().manual_seed(seed)
    coalition = torch.arange(n_agents) % n_groups
    phase = 2 * math.pi * coalition.double() / n_groups
    offset = phase_jitter * torch.randn(n_agents, generator=generator, dtype=torch.float64)
    phase = (phase + offset).float()
    module = OpinionDynamicsWeights(num_objectives, **module_kwargs)
    x2, concentration = simulate(module, phase, steps, period, generator)
    labels = find_clusters(x2[-1])
    conv = convergence_steps(x2, labels)
    settled = None if None in conv else max(conv)
    after = None
    if settled is not None:
        after = min(cluster_separation(x2[t], labels) for t in range(settled, steps + 1))
    return {
        "n_clusters": int(labels.max()) + 1,
        "labels": labels.tolist(),
        "convergence_steps": conv,
        "separation": cluster_separation(x2[-1], labels),
        "separation_after_convergence": after,
        "max_abs_x2": float(x2.abs().max()),
        "x2": x2,
        "concentration": concentration,
    }


def main(
    n_agents: int = 20,
    num_objectives: int = 3,
    n_groups: int = 3,
    steps: int = 100,
    period: float = 200.0,
    phase_jitter: float = 0.0,
    seed: int = 0,
    concentration_scale: float = 20.0,
    temperature: float = 0.5,
    output: str | Path = "weight_clustering.png",
    verbose: bool = True,
) -> dict:
    """Run the clustering demo and write the figure.

    The dynamics use the module's defaults (``dt``, ``substeps``, gains, attention sharpness):
    the ones docs/weights.md measures.

    Args:
        n_agents: number of agents ``N``.
        num_objectives: number of objectives ``K``.
        n_groups: number of coalitions (agents ``i`` with ``i % n_groups == c`` form coalition c).
        steps: number of env steps.
        period: period of the embeddings, in env steps.
        phase_jitter: std of a per-agent phase offset added to the coalition phase (radians).
            ``0`` gives equal embeddings inside a coalition (the setting the convergence
            figures in docs/weights.md use); with a jitter the clusters stay tight (spread about
            1e-4) but widen briefly where the min-max normalisation switches objective.
        seed: seed of the random initial states and phases.
        concentration_scale: scale of the concentration head (the module's default is ``K``).
            It and ``temperature`` only shape the Dirichlet (panel b), not the dynamics; the
            values here make the distributions of the clusters easy to tell apart.
        temperature: softmax temperature of the concentration head (the module's default is 1).
        output: path of the PNG.
        verbose: print the summary.

    Returns:
        The dictionary of :func:`run` without the trajectories, plus ``"output"``.
    """
    result = run(
        n_agents,
        num_objectives,
        n_groups,
        steps,
        period,
        phase_jitter,
        seed,
        concentration_scale=concentration_scale,
        temperature=temperature,
    )
    labels = torch.tensor(result["labels"])
    plot(result.pop("concentration"), labels, Path(output), seed)
    result.pop("x2")
    result["output"] = str(output)
    if verbose:
        print(f"clusters found: {result['n_clusters']} (coalitions: {n_groups})")
        for c, step in enumerate(result["convergence_steps"]):
            size = int((labels == c).sum())
            when = (
                "not converged" if step is None else f"spread < {SPREAD_TOL:g} from env step {step}"
            )
            print(f"  cluster {c}: {size} agents, {when}")
        after = result["separation_after_convergence"]
        print(
            f"smallest distance between cluster centres: {result['separation']:.3f} at the end, "
            + ("n/a" if after is None else f"{after:.3f}")
            + " over the steps after convergence (x2 units)"
        )
        print(f"max |x2| over the run: {result['max_abs_x2']:.3f}; figure: {output}")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=20)
    parser.add_argument("--objectives", type=int, default=3)
    parser.add_argument("--groups", type=int, default=3)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--period", type=float, default=200.0)
    parser.add_argument("--phase-jitter", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--concentration-scale", type=float, default=20.0)
    parser.add_argument("--temperature", type=float, default=0.5)
    parser.add_argument("--output", default="weight_clustering.png")
    args = parser.parse_args()
    main(
        n_agents=args.agents,
        num_objectives=args.objectives,
        n_groups=args.groups,
        steps=args.steps,
        period=args.period,
        phase_jitter=args.phase_jitter,
        seed=args.seed,
        concentration_scale=args.concentration_scale,
        temperature=args.temperature,
        output=args.output,
    )
