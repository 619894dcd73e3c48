"""OpinionDynamicsWeights and the Dirichlet sampler: Lemma 3 as implemented, clustering (Theorem 1),
decentralisation, equivariance, extreme inputs, the recurrent-state plumbing, the example."""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import (
    InteractionType,
    TensorDictModule,
    TensorDictSequential,
    set_interaction_type,
)
from torch import nn
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import step_mdp

from cimorl.envs import ResourceAssignmentEnv
from cimorl.modules import OpinionDynamicsWeights, make_weight_sampler
from cimorl.modules.ode_stability import integrate_fixed_step
from cimorl.modules.weights import max_stable_dt

ROOT = Path(__file__).resolve().parents[2]
EULER_DT = 5e-4  # accepted by the step-size check for the default bounds (see max_stable_dt)


# ---------------------------------------------------------------------------- helpers
pytestmark = pytest.mark.usefixtures("one_thread")  # tiny tensors (tests/conftest.py)


def _td(xi, adjacency=None, x1=None, x2=None, is_init=None, group="agents"):
    """A TensorDict with the module's inputs under ``group``; batch = all but the last two dims."""
    batch = xi.shape[:-2]
    agents = {"embedding": xi}
    for name, value in (("adjacency", adjacency), ("x1", x1), ("x2", x2)):
        if value is not None:
            agents[name] = value
    td = TensorDict({group: TensorDict(agents, batch_size=xi.shape[:-1])}, batch_size=batch)
    if is_init is not None:
        td["is_init"] = is_init
    return td


def _rollout(module, xi, adjacency, x1, x2, steps):
    """``steps`` env steps with fixed inputs; returns the final states."""
    for _ in range(steps):
        out = module(_td(xi, adjacency, x1, x2))
        x1, x2 = out["next", "agents", "x1"], out["next", "agents", "x2"]
    return x1, x2


def _random_connected(batch, n, p, generator):
    """Symmetric random graphs without self-loops, made connected by a ring."""
    upper = torch.rand(batch, n, n, generator=generator) < p
    adjacency = torch.triu(upper, diagonal=1)
    adjacency = adjacency | adjacency.transpose(-1, -2)
    idx = torch.arange(n)
    adjacency[:, idx, (idx + 1) % n] = True
    adjacency[:, (idx + 1) % n, idx] = True
    return adjacency


def _randomise_parameters(module, generator, scale=3.0):
    """Draw every raw parameter at random: the constrained values cover their allowed ranges."""
    with torch.no_grad():
        for name, param in module.named_parameters():
            noise = torch.randn(param.shape, generator=generator) * scale
            if name == "bias_xi":
                noise = torch.rand(param.shape, generator=generator) * 1.5 - 0.25
            param.copy_(noise)


def _spread(x2):
    """Largest difference between two agents, over objectives and batch: ``max |x2_i - x2_j|``."""
    return float((x2.amax(-2) - x2.amin(-2)).max())


# ---------------------------------------------------------------------------- construction
def test_rejects_too_large_dt_and_accepts_the_bound():
    with pytest.raises(ValueError, match=r"dt=0\.5 is too large.*dt <= "):
        OpinionDynamicsWeights(3, dt=0.5, integrator="rk4")
    with pytest.raises(ValueError, match="too large for integrator='euler'"):
        OpinionDynamicsWeights(3, dt=0.05, integrator="euler")
    # the bound reported by max_stable_dt is accepted, a slightly larger one is not
    for integrator in ("euler", "rk4"):
        best = max_stable_dt(integrator, gain_max=2.0, tau_min=0.1, tau_max=1.0)
        kwargs = dict(integrator=integrator, gain_max=2.0, gain_a=1.0, gain_b=1.0, tau_min=0.1)
        OpinionDynamicsWeights(3, dt=best * 0.999, **kwargs)
        with pytest.raises(ValueError, match="too large"):
            OpinionDynamicsWeights(3, dt=best * 1.01, **kwargs)
    # lower gains admit larger steps
    assert max_stable_dt("rk4", gain_max=1.0) > max_stable_dt("rk4", gain_max=4.0)
    # the ablation without dynamics has no step-size constraint
    OpinionDynamicsWeights(3, dt=10.0, mode="no_sync")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(mode="sync"), "mode must be one of"),
        (dict(integrator="rk2"), "integrator must be one of"),
        (dict(gain_a=5.0), r"gain_a must lie strictly inside \(0.0, 4.0\)"),
        (dict(tau=2.0), r"tau must lie strictly inside"),
        (dict(substeps=0), "substeps must be >= 1"),
        (dict(concentration_min=0.0), "concentration_min must be > 0"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        OpinionDynamicsWeights(3, **kwargs)


def test_missing_key_and_wrong_shapes_raise_with_the_key_name():
    module = OpinionDynamicsWeights(3)
    xi = torch.rand(2, 4, 3)
    adjacency = torch.zeros(2, 4, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"missing key \('agents', 'adjacency'\)"):
        module(_td(xi))
    with pytest.raises(ValueError, match=r"\('agents', 'embedding'\).*\[\*B, N, 3\]"):
        module(_td(torch.rand(2, 4, 5), adjacency))
    with pytest.raises(ValueError, match=r"\('agents', 'adjacency'\).*shape \[2, 4, 4\]"):
        module(_td(xi, torch.zeros(2, 4, 3, dtype=torch.bool)))
    with pytest.raises(ValueError, match=r"adjacency'\) must be bool"):
        module(_td(xi, adjacency.float()))
    with pytest.raises(ValueError, match=r"\('agents', 'x2'\) must have shape \[2, 4, 3\]"):
        module(_td(xi, adjacency, x2=torch.zeros(2, 4, 2)))
    with pytest.raises(ValueError, match=r"'is_init' must have shape \[2, 1\] or \[2, 4, 1\]"):
        module(_td(xi, adjacency, is_init=torch.zeros(2, 3, dtype=torch.bool)))
    with pytest.raises(ValueError, match="needs the number of agents"):
        module.make_tensordict_primer()


def test_keys_and_custom_group():
    module = OpinionDynamicsWeights(3, group="team_1")
    assert module.in_keys == [
        ("team_1", "embedding"),
        ("team_1", "adjacency"),
        ("team_1", "x1"),
        ("team_1", "x2"),
        "is_init",
    ]
    assert module.out_keys == [
        ("team_1", "concentration"),
        ("next", "team_1", "x1"),
        ("next", "team_1", "x2"),
    ]
    out = module(_td(torch.rand(4, 3), torch.zeros(4, 4, dtype=torch.bool), group="team_1"))
    assert out["team_1", "concentration"].shape == (4, 3)  # no batch dim at all
    # no_sync does not read the adjacency
    assert ("agents", "adjacency") not in OpinionDynamicsWeights(3, mode="no_sync").in_keys
    renamed = OpinionDynamicsWeights(3, embedding_key="xi", concentration_key="alpha")
    td = TensorDict({"xi": torch.rand(2, 3), "agents": {"adjacency": torch.ones(2, 2).bool()}}, [])
    assert renamed(td)["alpha"].shape == (2, 3)


# ---------------------------------------------------------------------------- Lemma 3
@pytest.mark.integration
@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_lemma3_box_holds_and_x1_obeys_its_bound_over_2000_substeps(integrator):
    """x2 stays in [-B, B] (projection), |x1(n) - x1(0)| <= n dt 2 W_B B (exact), all finite.

    Random parameters over their allowed ranges, random graphs and random embeddings redrawn at
    every env step, random initial states (x2 inside the box).
    """
    gen = torch.Generator().manual_seed(1 if integrator == "rk4" else 2)
    batch, n, k = 16, 6, 3
    substeps = 4 if integrator == "rk4" else 40
    steps = 2000 // substeps
    dt = 0.25 if integrator == "rk4" else EULER_DT
    for draw in range(3):
        module = OpinionDynamicsWeights(k, integrator=integrator, dt=dt, substeps=substeps)
        _randomise_parameters(module, gen)
        with torch.no_grad():
            bound = module.input_gain  # [K]
            rate = 2 * module.gain_b * bound  # max |dx1/dt| inside the box
            x1_0 = torch.randn(batch, n, k, generator=gen)
            x2 = (2 * torch.rand(batch, n, k, generator=gen) - 1) * bound
            x1 = x1_0
            for step in range(1, steps + 1):
                xi = torch.rand(batch, n, k, generator=gen) * 1.2 - 0.1  # some outside [0, 1]
                adjacency = torch.rand(batch, n, n, generator=gen) < 0.5  # asymmetric too
                out = module(_td(xi, adjacency, x1, x2))
                x1, x2 = out["next", "agents", "x1"], out["next", "agents", "x2"]
                assert (x2.abs() <= bound).all(), (draw, step)
                limit = step * substeps * dt * rate * (1 + 1e-5) + 1e-5
                assert ((x1 - x1_0).abs() <= limit).all(), (draw, step)
                assert torch.isfinite(out["agents", "concentration"]).all()


def test_discrete_lemma3_without_the_x1_term_holds_unprojected():
    """docs/weights.md: with x1 = 0 and dt (tau_max + 1 + gain_max) <= 1, one unprojected Euler
    step maps [-B, B] into [-(1 - dt tau) B, (1 - dt tau) B], for any attention and input."""
    gen = torch.Generator().manual_seed(13)
    batch, n, k = 64, 6, 3
    dt = 1.0 / (1.0 + 1.0 + 4.0)  # tau_max + XI_MAX + gain_max
    module = OpinionDynamicsWeights(k)
    for _ in range(5):
        _randomise_parameters(module, gen)
        with torch.no_grad():
            bound, tau = module.input_gain, module.tau
            xi = torch.rand(batch, n, k, generator=gen)
            xi[: batch // 2] = (xi[: batch // 2] > 0.5).float()  # extreme inputs 0 / 1
            mask = module.neighbourhood(torch.rand(batch, n, n, generator=gen) < 0.5)
            so_xi = module.embedding_attention(xi, mask)
            x2 = (2 * torch.rand(batch, n, k, generator=gen) - 1) * bound
            x2[: batch // 2] = torch.sign(x2[: batch // 2]) * bound  # on the boundary
            for _ in range(50):
                _, d2 = module.vector_field(torch.zeros_like(x2), x2, xi, so_xi, mask)
                x2 = x2 + dt * d2
                assert (x2.abs() <= (1 - dt * tau) * bound * (1 + 1e-6)).all()


def test_rk4_is_fourth_order_and_euler_first_order_inside_the_box():
    gen = torch.Generator().manual_seed(14)
    n, k = 5, 3
    xi = torch.rand(2, n, k, generator=gen, dtype=torch.float64)
    adjacency = torch.rand(2, n, n, generator=gen) < 0.6
    x1 = 0.1 * torch.randn(2, n, k, generator=gen, dtype=torch.float64)
    x2 = 0.2 * torch.rand(2, n, k, generator=gen, dtype=torch.float64) + 0.2

    def solve(integrator, dt, horizon=0.5):
        module = OpinionDynamicsWeights(
            k, integrator=integrator, dt=dt, substeps=round(horizon / dt), sharpness_x=5.0
        ).double()
        with torch.no_grad():
            return module.integrate(x1, x2, xi, adjacency)[1]

    ref = solve("rk4", 0.5 / 512)
    for integrator, dts, order in (("rk4", (0.0625, 0.03125), 4), ("euler", (5e-4, 2.5e-4), 1)):
        errors = [float((solve(integrator, dt) - ref).abs().max()) for dt in dts]
        assert errors[1] > 0
        ratio = errors[0] / errors[1]
        assert 2 ** (order - 0.5) < ratio < 2 ** (order + 0.5), (integrator, errors)


def test_without_projection_the_x1_term_would_leave_the_box():
    """The reason for the projection: the same random cases leave [-B, B] once unprojected."""
    gen = torch.Generator().manual_seed(0)
    module = OpinionDynamicsWeights(3, gain_a=0.5, gain_b=3.9, tau=0.06)
    batch, n, k = 32, 6, 3
    xi = torch.rand(batch, n, k, generator=gen)
    adjacency = _random_connected(batch, n, 0.5, gen)
    mask = module.neighbourhood(adjacency)
    with torch.no_grad():
        so_xi = module.embedding_attention(xi, mask)
        x1 = torch.randn(batch, n, k, generator=gen) * 2
        x2 = (2 * torch.rand(batch, n, k, generator=gen) - 1) * module.input_gain
        overshoot = 0.0
        for _ in range(200):  # unprojected Euler-RK: integrate the raw vector field
            d1, d2 = module.vector_field(x1, x2, xi, so_xi, mask)
            x1, x2 = x1 + 0.05 * d1, x2 + 0.05 * d2
            overshoot = max(overshoot, float((x2.abs() / module.input_gain).max()))
    assert overshoot > 1.05


# ---------------------------------------------------------------------------- Theorem 1
def test_equal_embeddings_on_a_connected_graph_reach_consensus():
    gen = torch.Generator().manual_seed(3)
    batch, n, k = 8, 7, 3
    xi = torch.rand(batch, 1, k, generator=gen).expand(batch, n, k).contiguous()
    adjacency = _random_connected(batch, n, 0.5, gen)
    x2 = 2 * torch.rand(batch, n, k, generator=gen) - 1
    module = OpinionDynamicsWeights(k)
    with torch.no_grad():
        _, x2_end = _rollout(module, xi, adjacency, torch.zeros_like(x2), x2, 60)
    assert _spread(x2) > 0.5
    assert _spread(x2_end) < 1e-4


def test_two_groups_with_different_embeddings_form_two_clusters():
    gen = torch.Generator().manual_seed(4)
    batch, n, k = 8, 8, 3
    group = torch.arange(n) % 2
    xi = torch.tensor([[1.0, 0.2, 0.0], [0.0, 0.3, 1.0]])[group].expand(batch, n, k).contiguous()
    adjacency = _random_connected(batch, n, 0.7, gen)
    x2 = 2 * torch.rand(batch, n, k, generator=gen) - 1
    with torch.no_grad():
        _, x2_end = _rollout(OpinionDynamicsWeights(k), xi, adjacency, torch.zeros_like(x2), x2, 60)
    a, b = x2_end[:, group == 0], x2_end[:, group == 1]
    assert _spread(a) < 1e-4 and _spread(b) < 1e-4
    separation = (a.mean(-2) - b.mean(-2)).norm(dim=-1)  # [batch]
    assert (separation > 0.5).all()
    # and the preferred objective follows the embedding
    assert (a.mean(-2).argmax(-1) == 0).all() and (b.mean(-2).argmax(-1) == 2).all()


def test_no_clust_drives_everyone_to_one_consensus():
    gen = torch.Generator().manual_seed(5)
    batch, n, k = 8, 8, 3
    group = torch.arange(n) % 2
    xi = torch.tensor([[1.0, 0.2, 0.0], [0.0, 0.3, 1.0]])[group].expand(batch, n, k).contiguous()
    adjacency = _random_connected(batch, n, 0.7, gen)
    x2 = 2 * torch.rand(batch, n, k, generator=gen) - 1
    module = OpinionDynamicsWeights(k, mode="no_clust")
    with torch.no_grad():
        _, x2_end = _rollout(module, xi, adjacency, torch.zeros_like(x2), x2, 80)
    assert _spread(x2_end) < 1e-4


def test_no_sync_maps_the_embedding_straight_to_the_concentration():
    module = OpinionDynamicsWeights(3, mode="no_sync", concentration_scale=3.0)
    xi = torch.tensor([[[1.0, 0.0, 0.5], [0.0, 1.0, 0.0]]])
    x2 = torch.full((1, 2, 3), 0.3)
    out = module(_td(xi, x2=x2))
    b = module.input_gain.detach()  # Xi in [0, 1] onto x2's box [-B, B]
    expected = module.concentration_min + 3.0 * torch.softmax(b * (2 * xi - 1), -1)
    torch.testing.assert_close(out["agents", "concentration"], expected)
    torch.testing.assert_close(out["next", "agents", "x2"], x2)  # states pass through


def test_no_sync_reaches_the_weights_of_the_full_model():
    """The ablation's cap on a weight is the full model's (x2 at the edge of its box), not e/(e+K-1)."""
    k = 6
    full = OpinionDynamicsWeights(k, concentration_scale=float(k))
    ablation = OpinionDynamicsWeights(k, mode="no_sync", concentration_scale=float(k))
    xi = torch.zeros(1, 1, k)
    xi[..., 0] = 1.0  # all preference on objective 0
    conc = ablation(_td(xi))["agents", "concentration"]
    mean = conc / conc.sum(-1, keepdim=True)
    edge = full.concentration(torch.cat([full.input_gain[:1], -full.input_gain[1:]]).detach())
    torch.testing.assert_close(mean[0, 0, 0], (edge / edge.sum())[0])
    assert mean[0, 0, 0] > torch.e / (torch.e + k - 1) + 0.1  # the old softmax(Xi) cap


# ---------------------------------------------------------------------------- decentralisation
def _path_graph(n):
    adjacency = torch.zeros(n, n, dtype=torch.bool)
    idx = torch.arange(n - 1)
    adjacency[idx, idx + 1] = True
    adjacency[idx + 1, idx] = True
    return adjacency


@pytest.mark.parametrize(
    "integrator, substeps, hops",
    [("euler", 1, 1), ("euler", 3, 3), ("rk4", 1, 4)],
)
def test_agents_beyond_reach_do_not_change_an_update_bit_for_bit(integrator, substeps, hops):
    """On a path graph, perturbing Xi/x1/x2 of an agent more than ``hops`` links away from agent 0
    (one communication round per vector-field evaluation) leaves agent 0's step unchanged exactly;
    perturbing an agent within reach changes it."""
    gen = torch.Generator().manual_seed(6)
    n, k = 9, 3
    dt = EULER_DT if integrator == "euler" else 0.25
    module = OpinionDynamicsWeights(k, integrator=integrator, dt=dt, substeps=substeps)
    _randomise_parameters(module, gen, scale=1.0)
    adjacency = _path_graph(n)
    xi = torch.rand(n, k, generator=gen)
    x1 = torch.randn(n, k, generator=gen)
    x2 = torch.rand(n, k, generator=gen) * 2 - 1
    with torch.no_grad():
        ref = module(_td(xi, adjacency, x1, x2))
        for j, name in itertools.product(range(1, n), ("xi", "x1", "x2")):
            inputs = {"xi": xi.clone(), "x1": x1.clone(), "x2": x2.clone()}
            inputs[name][j] = inputs[name][j] + torch.rand(k, generator=gen) * 0.5 + 0.1
            out = module(_td(inputs["xi"], adjacency, inputs["x1"], inputs["x2"]))
            for key in (("next", "agents", "x1"), ("next", "agents", "x2")):
                same = torch.equal(out[key][0], ref[key][0])
                if j > hops:
                    assert same, (j, name, key)
            changed = not all(
                torch.equal(out[key][0], ref[key][0])
                for key in (("next", "agents", "x1"), ("next", "agents", "x2"))
            )
            if j == 1:  # a direct neighbour is heard
                assert changed, (j, name)


def test_the_vector_field_of_agent_i_reads_only_its_neighbours():
    gen = torch.Generator().manual_seed(7)
    n, k = 7, 3
    module = OpinionDynamicsWeights(k)
    adjacency = torch.rand(n, n, generator=gen) < 0.4
    xi = torch.rand(n, k, generator=gen)
    x1 = torch.randn(n, k, generator=gen)
    x2 = torch.rand(n, k, generator=gen) * 2 - 1

    def field(xi, x1, x2):
        mask = module.neighbourhood(adjacency)
        return module.vector_field(x1, x2, xi, module.embedding_attention(xi, mask), mask)

    with torch.no_grad():
        ref = field(xi, x1, x2)
        for i in range(n):
            for j in range(n):
                if j == i or adjacency[i, j]:
                    continue
                # a non-neighbour with very different (even huge) values
                p_xi, p_x1, p_x2 = xi.clone(), x1.clone(), x2.clone()
                p_xi[j], p_x1[j], p_x2[j] = 1 - p_xi[j], p_x1[j] * 1e3, -p_x2[j]
                out = field(p_xi, p_x1, p_x2)
                assert torch.equal(out[0][i], ref[0][i]) and torch.equal(out[1][i], ref[1][i])


def test_disconnected_components_evolve_independently():
    gen = torch.Generator().manual_seed(8)
    k, sizes = 3, (4, 5)
    module = OpinionDynamicsWeights(k)
    parts = []
    for size in sizes:
        adjacency = _random_connected(1, size, 0.5, gen)[0]
        parts.append(
            (
                torch.rand(size, k, generator=gen),
                adjacency,
                torch.randn(size, k, generator=gen),
                torch.rand(size, k, generator=gen) * 2 - 1,
            )
        )
    joint_adj = torch.block_diag(*[p[1].float() for p in parts]).bool()
    with torch.no_grad():
        joint = _rollout(
            module,
            torch.cat([p[0] for p in parts]),
            joint_adj,
            torch.cat([p[2] for p in parts]),
            torch.cat([p[3] for p in parts]),
            20,
        )
        alone = [_rollout(module, *p, 20) for p in parts]
    # float32 through 20 x 16 field evaluations: the joint 9 x 9 and the separate 4 x 4 / 5 x 5
    # matmuls may round differently (2e-6 measured on an AMD EPYC); a leak between the
    # components would be of the order of the states (0.1-1)
    for state in range(2):
        torch.testing.assert_close(
            joint[state], torch.cat([a[state] for a in alone]), atol=1e-5, rtol=0
        )


# ---------------------------------------------------------------------------- exchanges
def _exchange_inputs(gen, n, k, batch=()):
    xi = torch.rand(*batch, n, k, generator=gen)
    x1 = torch.randn(*batch, n, k, generator=gen)
    x2 = torch.rand(*batch, n, k, generator=gen) * 2 - 1
    return xi, x1, x2


def _next_states(module, xi, adjacency, x1, x2):
    out = module(_td(xi, adjacency, x1, x2))
    return out["next", "agents", "x1"], out["next", "agents", "x2"]


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_exchanges_none_is_eq7_reading_current_neighbours_at_every_evaluation(integrator):
    """The default: Eq. (7) with the neighbours' current values in every evaluation, bit for bit
    (the reference below is the step as it was before ``exchanges`` existed)."""
    gen = torch.Generator().manual_seed(30)
    n, k = 6, 3
    dt = EULER_DT if integrator == "euler" else 0.25
    module = OpinionDynamicsWeights(k, integrator=integrator, dt=dt, substeps=3)
    assert module.exchanges is None
    _randomise_parameters(module, gen, scale=1.0)
    adjacency = torch.rand(2, n, n, generator=gen) < 0.5
    xi, x1, x2 = _exchange_inputs(gen, n, k, (2,))
    with torch.no_grad():
        mask = module.neighbourhood(adjacency)
        so_xi = module.embedding_attention(xi, mask)
        bound, gain_a, gain_b, tau = (
            module.input_gain,
            module.gain_a,
            module.gain_b,
            module.tau,
        )

        def field(y1, y2):
            y2 = torch.maximum(torch.minimum(y2, bound), -bound)
            so_x = module.state_attention(y2, mask)
            states = torch.cat([y1, y2], dim=-1)
            lap_xi = states - so_xi @ states
            lap_x = y2 - so_x @ y2
            dy1 = -lap_xi[..., k:] * gain_b
            dy2 = -(tau + xi) * y2 - lap_x * gain_a + lap_xi[..., :k] * gain_b + xi * bound
            return dy1, dy2

        expected = integrate_fixed_step(
            field, x1, x2, dt=dt, substeps=3, integrator=integrator, bound=bound
        )
        got = _next_states(module, xi, adjacency, x1, x2)
        module.exchanges = 1  # set and unset after construction: back to the default exactly
        assert not torch.equal(_next_states(module, xi, adjacency, x1, x2)[1], got[1])
        module.exchanges = None
        again = _next_states(module, xi, adjacency, x1, x2)
    for a, b, c in zip(expected, got, again, strict=True):
        assert torch.equal(a, b) and torch.equal(b, c)
    assert set(module.state_dict()) == set(OpinionDynamicsWeights(k).state_dict())


@pytest.mark.parametrize("exchanges", [1, 2])
def test_influence_travels_as_many_hops_per_step_as_there_are_exchanges(exchanges):
    """Path graph 0-1-2-...: with E exchanges an agent more than E hops from agent 0 cannot change
    agent 0's step (bit for bit), whether its Xi, x1 or x2 changes; one E hops away does. Without
    the option (16 rounds with RK4) the agent E + 1 hops away is heard within the same step."""
    gen = torch.Generator().manual_seed(31)
    n, k = 6, 3
    module = OpinionDynamicsWeights(k, substeps=4, exchanges=exchanges)
    default = OpinionDynamicsWeights(k, substeps=4)
    adjacency = _path_graph(n)
    xi, x1, x2 = _exchange_inputs(gen, n, k)

    def agent0(mod, j=None, name=None):
        inputs = {"xi": xi.clone(), "x1": x1.clone(), "x2": x2.clone()}
        if j is not None:
            inputs[name][j] = (inputs[name][j] + 0.3).clamp(max=1.0) if name == "xi" else -1.5
        with torch.no_grad():
            s1, s2 = _next_states(mod, inputs["xi"], adjacency, inputs["x1"], inputs["x2"])
        return torch.cat([s1[0], s2[0]])

    ref, ref_default = agent0(module), agent0(default)
    for name in ("xi", "x1", "x2"):
        for j in range(exchanges + 1, n):
            assert torch.equal(agent0(module, j, name), ref), (j, name)
        assert not torch.equal(agent0(module, exchanges, name), ref), name
        assert not torch.equal(agent0(default, exchanges + 1, name), ref_default), name


@pytest.mark.parametrize("mode", ["full", "no_clust"])
def test_euler_with_one_exchange_per_evaluation_equals_the_default_exactly(mode):
    gen = torch.Generator().manual_seed(32)
    n, k, substeps = 7, 4, 6
    kwargs = dict(integrator="euler", dt=EULER_DT, substeps=substeps, mode=mode)
    module = OpinionDynamicsWeights(k, **kwargs)
    _randomise_parameters(module, gen, scale=1.0)
    adjacency = torch.rand(3, n, n, generator=gen) < 0.5
    xi, x1, x2 = _exchange_inputs(gen, n, k, (3,))
    x2 = x2 * 3  # partly outside the box: the held x2 is projected like the own one
    with torch.no_grad():
        ref = _rollout(module, xi, adjacency, x1, x2, 3)
        module.exchanges = substeps  # every Euler evaluation starts with a fresh exchange
        same = _rollout(module, xi, adjacency, x1, x2, 3)
        module.exchanges = substeps // 2  # two evaluations per exchange: no longer the same
        fewer = _rollout(module, xi, adjacency, x1, x2, 3)
    assert all(torch.equal(a, b) for a, b in zip(ref, same, strict=True))
    assert not torch.equal(ref[1], fewer[1])


@pytest.mark.parametrize("mode", ["full", "no_clust"])
def test_between_exchanges_agent_i_sees_its_own_current_row_and_its_neighbours_held_rows(mode):
    """Row i of the field with held values is the default field evaluated on the world as i sees
    it: its own current (x1, x2) and everyone else's held ones (So_x's self-similarity included)."""
    gen = torch.Generator().manual_seed(34)
    n, k = 6, 3
    module = OpinionDynamicsWeights(k, mode=mode)
    _randomise_parameters(module, gen, scale=1.0)
    adjacency = torch.rand(2, n, n, generator=gen) < 0.6
    xi, x1, x2 = _exchange_inputs(gen, n, k, (2,))
    _, held1, held2 = _exchange_inputs(gen, n, k, (2,))
    with torch.no_grad():
        mask = module.neighbourhood(adjacency)
        so_xi = module.embedding_attention(xi, mask)
        dx1, dx2 = module.vector_field(x1, x2, xi, so_xi, mask, held=(held1, held2))
        for i in range(n):
            view1, view2 = held1.clone(), held2.clone()
            view1[:, i], view2[:, i] = x1[:, i], x2[:, i]
            e1, e2 = module.vector_field(view1, view2, xi, so_xi, mask)
            torch.testing.assert_close(dx1[:, i], e1[:, i], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(dx2[:, i], e2[:, i], rtol=1e-5, atol=1e-6)
        # and it differs from reading the neighbours' current values
        assert not torch.allclose(dx2, module.vector_field(x1, x2, xi, so_xi, mask)[1])


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_an_isolated_agent_is_unaffected_by_exchanges(integrator):
    gen = torch.Generator().manual_seed(33)
    n, k = 6, 3
    dt = EULER_DT if integrator == "euler" else 0.25
    module = OpinionDynamicsWeights(k, integrator=integrator, dt=dt, substeps=4)
    _randomise_parameters(module, gen, scale=1.0)
    adjacency = _random_connected(1, n, 0.6, gen)[0]
    adjacency[3, :] = False  # agent 3 hears nobody and nobody hears it
    adjacency[:, 3] = False
    xi, x1, x2 = _exchange_inputs(gen, n, k)
    with torch.no_grad():
        ref = _next_states(module, xi, adjacency, x1, x2)
        for exchanges in (1, 2, 4):
            module.exchanges = exchanges
            out = _next_states(module, xi, adjacency, x1, x2)
            for a, b in zip(ref, out, strict=True):
                assert torch.equal(a[3], b[3]), exchanges
            if integrator == "rk4" or exchanges < 4:  # (Euler with 4 is the default exactly)
                assert not torch.equal(ref[1], out[1])  # the connected agents are affected


def test_bad_exchanges_raise_naming_the_value_and_rekeyed_keeps_it():
    for value in (0, -2, 1.5, "2", True):
        with pytest.raises(
            ValueError, match=rf"exchanges must be None or an int >= 1, got {value!r}"
        ):
            OpinionDynamicsWeights(3, exchanges=value)
    with pytest.raises(ValueError, match=r"exchanges=3 must divide substeps=4"):
        OpinionDynamicsWeights(3, exchanges=3)
    with pytest.raises(ValueError, match=r"exchanges=8 must divide substeps=4"):
        OpinionDynamicsWeights(3, exchanges=8)
    module = OpinionDynamicsWeights(3, substeps=6, exchanges=3)
    with pytest.raises(ValueError, match=r"exchanges=4 must divide substeps=6"):
        module.exchanges = 4
    assert module.exchanges == 3  # a refused value leaves the old one
    module.exchanges = 2
    assert module.rekeyed("team_1").exchanges == 2
    module.substeps = 5  # changed behind its back: the step refuses instead of guessing
    with pytest.raises(ValueError, match=r"exchanges=2 must divide substeps=5"):
        module(_td(torch.rand(4, 3), torch.ones(4, 4, dtype=torch.bool)))


# ---------------------------------------------------------------------------- equivariance
@pytest.mark.parametrize("mode", ["full", "no_clust", "no_sync"])
def test_permuting_agents_permutes_the_outputs(mode):
    gen = torch.Generator().manual_seed(9)
    batch, n, k = 3, 6, 4
    module = OpinionDynamicsWeights(k, mode=mode)
    _randomise_parameters(module, gen, scale=1.0)
    xi = torch.rand(batch, n, k, generator=gen)
    adjacency = torch.rand(batch, n, n, generator=gen) < 0.5
    x1 = torch.randn(batch, n, k, generator=gen)
    x2 = torch.rand(batch, n, k, generator=gen) * 2 - 1
    perm = torch.randperm(n, generator=gen)
    with torch.no_grad():
        ref = module(_td(xi, adjacency, x1, x2))
        out = module(_td(xi[:, perm], adjacency[:, perm][:, :, perm], x1[:, perm], x2[:, perm]))
    for key in (
        ("agents", "concentration"),
        ("next", "agents", "x1"),
        ("next", "agents", "x2"),
    ):
        torch.testing.assert_close(out[key], ref[key][:, perm], atol=1e-6, rtol=1e-5)


# ---------------------------------------------------------------------------- extreme inputs
@pytest.mark.parametrize(
    "case",
    ["all_equal", "zeros", "large", "negative", "zero_states", "isolated", "single_agent"],
)
def test_extreme_inputs_give_positive_finite_concentrations_and_finite_gradients(case):
    gen = torch.Generator().manual_seed(10)
    batch, n, k = 4, 5, 3
    xi = torch.rand(batch, n, k, generator=gen)
    adjacency = torch.rand(batch, n, n, generator=gen) < 0.5
    x1 = torch.randn(batch, n, k, generator=gen)
    x2 = torch.rand(batch, n, k, generator=gen) * 2 - 1
    if case == "all_equal":
        xi = torch.full((batch, n, k), 0.5)
        x2 = torch.full((batch, n, k), 0.3)
    elif case == "zeros":
        xi = torch.zeros(batch, n, k)
    elif case == "large":
        xi, x1, x2 = xi * 1e6, x1 * 1e6, x2 * 1e6
    elif case == "negative":
        xi = -xi * 1e3
    elif case == "zero_states":
        x1, x2 = torch.zeros_like(x1), torch.zeros_like(x2)
    elif case == "isolated":
        adjacency = torch.zeros_like(adjacency)
    elif case == "single_agent":
        xi, x1, x2 = xi[:, :1], x1[:, :1], x2[:, :1]
        adjacency = adjacency[:, :1, :1]
    xi = xi.requires_grad_()
    x2_in = x2.clone().requires_grad_()
    module = OpinionDynamicsWeights(k)
    out = module(_td(xi, adjacency, x1, x2_in))
    concentration = out["agents", "concentration"]
    assert torch.isfinite(concentration).all() and (concentration > 0).all()
    assert torch.isfinite(out["next", "agents", "x1"]).all()
    loss = (concentration.log() * torch.rand(concentration.shape, generator=gen)).sum()
    loss = loss + out["next", "agents", "x2"].pow(2).sum()
    loss.backward()
    grads = [p.grad for p in module.parameters()] + [xi.grad, x2_in.grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


def test_gradients_reach_every_parameter():
    gen = torch.Generator().manual_seed(11)
    module = OpinionDynamicsWeights(3)
    xi = torch.rand(2, 5, 3, generator=gen)
    adjacency = torch.rand(2, 5, 5, generator=gen) < 0.6
    out = module(_td(xi, adjacency, torch.randn(2, 5, 3, generator=gen), torch.rand(2, 5, 3)))
    (out["agents", "concentration"] * torch.rand(2, 5, 3, generator=gen)).sum().backward()
    for name, param in module.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name


def test_is_init_resets_the_states():
    gen = torch.Generator().manual_seed(12)
    module = OpinionDynamicsWeights(3)
    xi = torch.rand(4, 5, 3, generator=gen)
    adjacency = torch.rand(4, 5, 5, generator=gen) < 0.5
    x1, x2 = torch.randn(4, 5, 3, generator=gen), torch.rand(4, 5, 3, generator=gen)
    is_init = torch.tensor([[True], [False], [True], [False]])
    with torch.no_grad():
        out = module(_td(xi, adjacency, x1, x2, is_init=is_init))
        fresh = module(_td(xi, adjacency, torch.zeros_like(x1), torch.zeros_like(x2)))
        kept = module(_td(xi, adjacency, x1, x2))
    for key in (("next", "agents", "x2"), ("agents", "concentration")):
        torch.testing.assert_close(out[key][is_init[:, 0]], fresh[key][is_init[:, 0]])
        torch.testing.assert_close(out[key][~is_init[:, 0]], kept[key][~is_init[:, 0]])
    # per-agent flags [*B, N, 1] work too
    per_agent = is_init[:, :, None].expand(4, 5, 1)
    out2 = module(_td(xi, adjacency, x1, x2, is_init=per_agent))
    torch.testing.assert_close(out2["next", "agents", "x2"], out["next", "agents", "x2"])


# ---------------------------------------------------------------------------- parameter sharing
def test_rekeyed_shares_the_parameters_and_computes_the_same_function():
    gen = torch.Generator().manual_seed(21)
    module = OpinionDynamicsWeights(3, n_agents=5)
    _randomise_parameters(module, gen, scale=1.0)
    twin = module.rekeyed("team_1")
    assert twin.in_keys == [
        ("team_1", "embedding"),
        ("team_1", "adjacency"),
        ("team_1", "x1"),
        ("team_1", "x2"),
        "is_init",
    ]
    assert twin.n_agents == 5 and twin.mode == module.mode and twin.dt == module.dt
    params = dict(module.named_parameters())
    assert dict(twin.named_parameters()).keys() == params.keys()
    assert all(p is params[n] for n, p in twin.named_parameters())
    assert all(b is dict(module.named_buffers())[n] for n, b in twin.named_buffers())

    xi = torch.rand(2, 5, 3, generator=gen)
    adjacency = torch.rand(2, 5, 5, generator=gen) < 0.5
    x1, x2 = torch.randn(2, 5, 3, generator=gen), torch.rand(2, 5, 3, generator=gen)

    def outputs(mod, group):
        out = mod(_td(xi, adjacency, x1, x2, group=group))
        return [out[group, "concentration"], out["next", group, "x1"], out["next", group, "x2"]]

    for a, b in zip(outputs(module, "agents"), outputs(twin, "team_1"), strict=True):
        assert torch.equal(a, b)
    # one optimiser step through the twin moves the original
    before = [t.detach().clone() for t in outputs(module, "agents")]
    optim = torch.optim.SGD(twin.parameters(), lr=0.5)
    outputs(twin, "team_1")[0].log().sum().backward()
    optim.step()
    after = outputs(module, "agents")
    assert not torch.equal(after[0], before[0])
    for a, b in zip(after, outputs(twin, "team_1"), strict=True):
        assert torch.equal(a, b)


def test_rekeyed_moves_the_keys_under_the_group_and_takes_overrides():
    module = OpinionDynamicsWeights(
        3, mode="no_sync", embedding_key=("agents", "xi"), concentration_key="alpha"
    )
    twin = module.rekeyed(("teams", "red"), n_agents=4)
    assert twin.embedding_key == ("teams", "red", "xi")  # under the old group: moved
    assert twin.concentration_key == "alpha"  # elsewhere: kept
    assert twin.x2_key == ("teams", "red", "x2") and twin.is_init_key == "is_init"
    assert twin.mode == "no_sync" and twin.n_agents == 4
    again = module.rekeyed("team_2", embedding_key=None, is_init_key=("team_2", "is_init"))
    assert again.embedding_key == ("team_2", "embedding")
    assert again.is_init_key == ("team_2", "is_init")
    with pytest.raises(ValueError, match=r"rekeyed can only change .*\['dt'\]"):
        module.rekeyed("team_1", dt=0.1)


# ---------------------------------------------------------------------------- sampler
def test_sampler_draws_on_the_simplex_and_the_deterministic_mode_is_the_mean():
    torch.manual_seed(0)
    sampler = make_weight_sampler()
    alpha = torch.rand(3, 5, 4) * 5 + 0.05
    td = TensorDict({"agents": TensorDict({"concentration": alpha}, [3, 5])}, [3])
    out = sampler(td.clone())
    w = out["agents", "weights"]
    assert w.shape == (3, 5, 4) and (w >= 0).all()
    torch.testing.assert_close(w.sum(-1), torch.ones(3, 5))
    log_prob = out["agents", "weights_log_prob"]
    torch.testing.assert_close(log_prob, torch.distributions.Dirichlet(alpha).log_prob(w))
    assert not torch.equal(sampler(td.clone())["agents", "weights"], w)  # random by default
    for mode in (InteractionType.DETERMINISTIC, InteractionType.MEAN):
        with set_interaction_type(mode):
            mean = sampler(td.clone())["agents", "weights"]
        torch.testing.assert_close(mean, alpha / alpha.sum(-1, keepdim=True))


def test_sampler_keys_and_log_prob_gradient():
    sampler = make_weight_sampler(group="team_0", log_prob_key=("team_0", "w_lp"))
    assert sampler.out_keys[0] == ("team_0", "weights")
    alpha = (torch.rand(2, 3, 3) + 0.5).requires_grad_()
    td = TensorDict({"team_0": TensorDict({"concentration": alpha}, [2, 3])}, [2])
    out = sampler(td)
    out["team_0", "w_lp"].sum().backward()
    assert torch.isfinite(alpha.grad).all() and alpha.grad.abs().sum() > 0


# ---------------------------------------------------------------------------- in an env
class _Embed(nn.Module):
    """Stand-in encoder: sigmoid of a linear map of the agent's position, K = 6."""

    def __init__(self):
        super().__init__()
        self.linear = nn.Linear(2, 6)

    def forward(self, position):
        return torch.sigmoid(self.linear(position))


def _policy(module):
    torch.manual_seed(0)
    return TensorDictSequential(
        TensorDictModule(
            _Embed(),
            in_keys=[("agents", "observation", "position")],
            out_keys=[("agents", "embedding")],
        ),
        module,
        make_weight_sampler(),
        TensorDictModule(
            nn.Sequential(nn.Linear(6, 2), nn.Tanh()),
            in_keys=[("agents", "weights")],
            out_keys=[("agents", "action")],
        ),
    )


def test_primer_rollout_on_the_resource_env_carries_and_resets_the_states():
    module = OpinionDynamicsWeights(6)
    env = ResourceAssignmentEnv(num_envs=4, seed=0)
    env = TransformedEnv(env, Compose(InitTracker(), module.make_tensordict_primer(5)))
    policy = _policy(module)
    with torch.no_grad():
        data = env.rollout(5, policy, break_when_any_done=False)
    agents = data["agents"]
    assert agents["x1"].shape == agents["x2"].shape == (4, 5, 5, 6)
    assert data["next", "agents", "x2"].shape == (4, 5, 5, 6)
    assert agents["concentration"].shape == (4, 5, 5, 6) and (agents["concentration"] > 0).all()
    assert data["is_init"][:, 0].all() and not data["is_init"][:, 1:].any()
    assert (agents["x2"][:, 0] == 0).all() and (agents["x1"][:, 0] == 0).all()
    # the next state of step t is the state read at step t + 1
    torch.testing.assert_close(agents["x2"][:, 1:], data["next", "agents", "x2"][:, :-1])
    torch.testing.assert_close(agents["x1"][:, 1:], data["next", "agents", "x1"][:, :-1])
    assert (agents["x2"][:, -1] != 0).any()

    # a partial reset zeroes the states of the reset envs only and flags them with is_init
    td = step_mdp(data[:, -1])
    assert (td["agents", "x2"] != 0).any(dim=(-1, -2)).all()
    reset = torch.tensor([[True], [False], [True], [False]])
    td["_reset"] = reset
    with torch.no_grad():
        td = env.reset(td)
    assert torch.equal(td["is_init"], reset)
    assert (td["agents", "x2"][reset[:, 0]] == 0).all()
    assert (td["agents", "x2"][~reset[:, 0]] != 0).any(dim=(-1, -2)).all()
    # and the module restarts those envs from zero even if stale states were left in the td
    stale = td.clone()
    stale["agents", "x2"] = torch.ones_like(stale["agents", "x2"])
    with torch.no_grad():
        a = policy[:2](stale)["next", "agents", "x2"]
        b = policy[:2](td.clone())["next", "agents", "x2"]
    torch.testing.assert_close(a[reset[:, 0]], b[reset[:, 0]])


# ---------------------------------------------------------------------------- the example
def test_clustering_example_runs_and_finds_the_coalitions(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location(
        "weight_clustering", ROOT / "examples" / "weight_clustering.py"
    )
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    output = tmp_path / "clusters.png"
    summary = example.main(n_agents=9, n_groups=3, steps=40, output=output)
    assert output.exists() and output.stat().st_size > 10_000
    assert summary["n_clusters"] == 3
    assert all(step is not None and step < 30 for step in summary["convergence_steps"])
    assert summary["separation"] >= 0.2
    labels = torch.tensor(summary["labels"])
    coalition = torch.arange(9) % 3
    for c in range(3):  # clusters are exactly the coalitions
        assert len(set(labels[coalition == c].tolist())) == 1
    printed = capsys.readouterr().out
    assert "clusters found: 3" in printed and "from env step" in printed
