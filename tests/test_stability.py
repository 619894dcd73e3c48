"""The closed-loop stability certificate (Sec. VI, Theorem 2) as implemented in ``cimorl.stability``.

Every Lipschitz bound is checked against the largest local Jacobian norm found on random inputs
(a lower bound of the true constant, by central differences in float64) and must not be absurdly
loose; the ratios measured here are quoted in docs/stability.md. The contraction rates are checked
against simulated trajectories, the Appendix's algebra numerically, and the verdict against an
independent eigenvalue test of the small-gain comparison matrix.
"""

from __future__ import annotations

import copy
import json
import math

import pytest
import torch

from cimorl.envs import (
    LeafSpec,
    ResourceAssignmentConfig,
    ResourceAssignmentEnv,
    ResourceAssignmentScenario,
)
from cimorl.modules import (
    AttackDefendEncoder,
    FlatEncoder,
    OpinionDynamicsWeights,
    ResourceEncoder,
    WeightConditionedHead,
    make_resource_modules,
)
from cimorl.modules.ode_stability import integrate_fixed_step
from cimorl.stability import (
    EPSILON,
    Region,
    certify,
    contraction_metric,
    embedding_coupling,
    encoder_lipschitz,
    encoder_scores,
    leaf_motion,
    measure_region,
    mlp_lipschitz,
    normalisation_lipschitz,
    observation_lipschitz,
    pd_contraction_rate,
    pd_system_matrix,
    policy_feature_lipschitz,
    policy_weight_lipschitz,
    small_gain_rate,
    weight_contraction_rate,
    weight_output_lipschitz,
)

D, K_CONSUMERS, N_MATES, RESOURCES = 2, 4, 4, 3


pytestmark = pytest.mark.usefixtures("one_thread")  # tiny tensors (tests/conftest.py)


# ---------------------------------------------------------------------------- helpers
def _jacobian(fn, x: torch.Tensor, h: float = 1e-6) -> torch.Tensor:
    """Central-difference Jacobian ``[B, m, n]`` of ``fn: [B, n] -> [B, m]`` (float64)."""
    eye = torch.eye(x.shape[-1], dtype=x.dtype)
    with torch.no_grad():
        cols = [(fn(x + h * e) - fn(x - h * e)) / (2 * h) for e in eye]
    return torch.stack(cols, -1)


def _norm_2_to_inf(jac: torch.Tensor) -> float:
    """``max_B max_k |J_k|_2``: the (2 -> ∞) norm, largest over the batch."""
    return float(jac.pow(2).sum(-1).sqrt().amax())


def _norm_2_to_2(jac: torch.Tensor) -> float:
    return float(torch.linalg.matrix_norm(jac, 2).amax())


def _norm_inf_to_inf(jac: torch.Tensor) -> float:
    return float(jac.abs().sum(-1).amax())


def _minmax(scores: torch.Tensor) -> torch.Tensor:
    low = scores.amin(-1, keepdim=True)
    return (scores - low) / (scores.amax(-1, keepdim=True) - low)


def _uniform(gen: torch.Generator, *shape: int, scale: float = 1.0) -> torch.Tensor:
    """Uniform on ``[-scale, scale]`` (float64)."""
    return scale * (2 * torch.rand(*shape, generator=gen, dtype=torch.float64) - 1)


def _resource_inputs(gen: torch.Generator, batch: int):
    """Random ResourceEncoder inputs ``[B, 1, ...]`` (half of them with every teammate visible)."""

    def u(*shape: int, scale: float = 1.0) -> torch.Tensor:
        return _uniform(gen, batch, 1, *shape, scale=scale)

    mask = torch.rand(batch, 1, N_MATES, generator=gen) < 0.5
    mask[: batch // 2] = True
    resources = torch.randint(0, 4, (batch, 1, K_CONSUMERS, RESOURCES), generator=gen).double()
    mates = u(N_MATES, D, scale=2.0) * mask.unsqueeze(-1)
    return [u(D), u(D), u(K_CONSUMERS, D, scale=2.0), resources, mates, mask]


RESOURCE_SHAPES = {
    "velocity": (D,),
    "position": (D,),
    "consumers/rel_pos": (K_CONSUMERS, D),
    "consumers/resources": (K_CONSUMERS, RESOURCES),
    "teammates/rel_pos": (N_MATES, D),
    "teammates/mask": (N_MATES,),
}
#: the same leaves as the scenario declares them (a consumer's resources move only at deliveries)
RESOURCE_LEAVES = ResourceAssignmentScenario(
    ResourceAssignmentConfig(
        n_agents=N_MATES + 1, n_consumers=K_CONSUMERS, n_resources=RESOURCES, dim=D
    )
).observation_leaves


def _moving_jacobians(encoder, inputs, moving):
    """Jacobians of (features, raw scores) w.r.t. the moving leaves ``moving`` (indices into inputs)."""
    batch = inputs[0].shape[0]
    sizes = [inputs[i][:, 0].flatten(1).shape[-1] for i in moving]
    flat0 = torch.cat([inputs[i][:, 0].flatten(1) for i in moving], -1)

    def run(flat: torch.Tensor, which: int) -> torch.Tensor:
        parts, args = flat.split(sizes, -1), list(inputs)
        for i, part in zip(moving, parts, strict=True):
            args[i] = part.reshape(inputs[i].shape)
        out = encoder_scores(encoder, *args)[which]
        return out.reshape(batch, -1)

    return _jacobian(lambda f: run(f, 0), flat0), _jacobian(lambda f: run(f, 1), flat0)


def _small_modules(env: ResourceAssignmentEnv, **kwargs):
    torch.manual_seed(0)
    return make_resource_modules(env, features=8, hidden=(8, 8), **kwargs)


# ---------------------------------------------------------------------------- encoder Z
def test_resource_encoder_bounds_exceed_local_jacobians_and_are_not_absurdly_loose():
    torch.manual_seed(0)
    encoder = ResourceEncoder(dim=D).double()
    inputs = _resource_inputs(torch.Generator().manual_seed(1), 512)
    jac_f, jac_s = _moving_jacobians(encoder, inputs, moving=[0, 1, 2, 4])
    bound = encoder_lipschitz(encoder, RESOURCE_SHAPES)
    score_ratio = bound.scores / _norm_2_to_inf(jac_s)
    feature_ratio = bound.features / _norm_2_to_2(jac_f)
    # measured (seed 0, default sizes): scores 81, features 22 (52-81 and 22-26 over seeds 0-2).
    # Each sub-network alone is within 2.5-3.5x (next test); the chain φ1 -> Σ -> φ2 -> g -> score
    # compounds that, and a random score vector sees ~1/sqrt(F) of the feature Jacobian
    assert 1.0 <= score_ratio < 150.0, score_ratio
    assert 1.0 <= feature_ratio < 50.0, feature_ratio


def test_one_mlp_bound_is_within_a_few_times_its_local_jacobians():
    torch.manual_seed(0)
    encoder = ResourceEncoder(dim=D).double()
    gen = torch.Generator().manual_seed(11)
    for net, width in ((encoder.teammates.phi1, D), (encoder.collision.g, 2 * D + 32)):
        x = 2 * (2 * torch.rand(2048, width, generator=gen, dtype=torch.float64) - 1)
        ratio = mlp_lipschitz(net) / _norm_2_to_2(_jacobian(net, x))
        assert 1.0 <= ratio < 5.0, ratio  # measured 3.6 (φ1) and 2.9 (g)


def test_attack_defend_encoder_bound_exceeds_local_jacobians():
    torch.manual_seed(0)
    teams, n = 3, 2
    encoder = AttackDefendEncoder(dim=D).double()
    gen = torch.Generator().manual_seed(2)
    b = 256
    inputs = [
        _uniform(gen, b, 1, D),
        _uniform(gen, b, 1, D),
        _uniform(gen, b, 1, teams, D, scale=2.0),
        _uniform(gen, b, 1, n - 1, D, scale=2.0),
        torch.ones(b, 1, n - 1, dtype=torch.bool),
        _uniform(gen, b, 1, teams - 1, n, D, scale=2.0),
        torch.ones(b, 1, teams - 1, n, dtype=torch.bool),
    ]
    shapes = {
        "velocity": (D,),
        "position": (D,),
        "safe_areas/rel_pos": (teams, D),
        "teammates/rel_pos": (n - 1, D),
        "teammates/mask": (n - 1,),
        "opponents/rel_pos": (teams - 1, n, D),
        "opponents/mask": (teams - 1, n),
    }
    jac_f, jac_s = _moving_jacobians(encoder, inputs, moving=[0, 1, 2, 3, 5])
    bound = encoder_lipschitz(encoder, shapes)
    # measured: scores 80, features 24 (as for the resource encoder)
    assert 1.0 <= bound.scores / _norm_2_to_inf(jac_s) < 150.0
    assert 1.0 <= bound.features / _norm_2_to_2(jac_f) < 50.0


def test_flat_encoder_bound_exceeds_local_jacobians():
    torch.manual_seed(0)
    encoder = FlatEncoder(10, num_objectives=3).double()
    x = 2 * torch.rand(512, 1, 10, generator=torch.Generator().manual_seed(3)).double() - 1
    jac_f, jac_s = _moving_jacobians(encoder, [x], moving=[0])
    bound = encoder_lipschitz(encoder, {})
    # measured: scores 8.1, features 2.5 (one MLP and a score layer)
    assert 1.0 <= bound.scores / _norm_2_to_inf(jac_s) < 20.0
    assert 1.0 <= bound.features / _norm_2_to_2(jac_f) < 10.0


def test_minmax_bound_is_attained_at_the_span_floor():
    gen = torch.Generator().manual_seed(4)
    scores = torch.rand(256, 6, generator=gen, dtype=torch.float64)
    floor = 0.2
    scores = scores / (scores.amax(-1, keepdim=True) - scores.amin(-1, keepdim=True)) * floor
    ratio = normalisation_lipschitz("minmax", floor) / _norm_inf_to_inf(_jacobian(_minmax, scores))
    assert ratio == pytest.approx(1.0, rel=1e-5)  # tight: rows sum to exactly 2 / span
    softmax = _norm_inf_to_inf(_jacobian(lambda s: s.softmax(-1), 6 * scores))
    assert 1.0 <= normalisation_lipschitz("softmax", floor) / softmax < 2.1  # measured 1.07


def test_observation_bound_matches_the_resource_observation():
    """|δo_i| for the real observation map (p_i - ds_k, p_i - p_j) never exceeds L_obs max_j |δx_j|."""
    n, k = N_MATES + 1, K_CONSUMERS
    gen = torch.Generator().manual_seed(5)
    dp, dv = torch.randn(512, n, D, generator=gen), torch.randn(512, n, D, generator=gen)
    dp[:256, 1:] = -dp[:256, :1]  # worst case: every teammate moves against agent 0
    dv[:256, 1:] = 0
    do = torch.cat(
        [
            dv[:, 0],
            dp[:, 0],
            dp[:, :1].expand(-1, k, -1).flatten(1),
            (dp[:, :1] - dp[:, 1:]).flatten(1),
        ],
        -1,
    )
    scale = torch.cat([dp, dv], -1).norm(dim=-1).amax(-1)  # max_j |δx_j|_2
    assert {k: v.shape for k, v in RESOURCE_LEAVES.items()} == RESOURCE_SHAPES
    ratio = observation_lipschitz(RESOURCE_LEAVES) / float((do.norm(dim=-1) / scale).amax())
    assert 1.0 <= ratio < 1.2  # measured 1.0004 (dv = 0, all teammates moving against agent 0)


def test_unknown_layers_and_leaves_are_named():
    encoder = ResourceEncoder(dim=D)
    encoder.deliver.g[1] = torch.nn.GELU()
    with pytest.raises(TypeError, match="GELU"):
        encoder_lipschitz(encoder, RESOURCE_SHAPES)
    with pytest.raises(ValueError, match=r"'battery'.*motion="):
        observation_lipschitz({**RESOURCE_LEAVES, "battery": (1,)})
    with pytest.raises(ValueError, match="'consumers/resources'"):
        observation_lipschitz(RESOURCE_SHAPES)  # a bare shape: the name alone does not say
    with pytest.raises(ValueError, match=r"LeafSpec\.motion"):
        LeafSpec((1,), motion="sometimes")


def test_a_leaf_declares_how_it_moves_and_the_bound_counts_it():
    """A scenario's own leaf names need no edit of cimorl.stability: ``LeafSpec.motion`` says."""
    base = {"velocity": (2,), "position": (2,)}
    assert observation_lipschitz(base) == 1.0
    beacons = {**base, "beacons/offset": LeafSpec((3, 2), motion="fixed")}
    assert observation_lipschitz(beacons) == pytest.approx(math.sqrt(1 + 3))
    crowd = {**base, "crowd/offset": LeafSpec((3, 2), motion="agents")}
    assert observation_lipschitz(crowd) == pytest.approx(math.sqrt(1 + 4 * 3))
    charge = {**base, "battery": LeafSpec((1,), motion="none")}
    assert observation_lipschitz(charge) == 1.0
    assert leaf_motion("teammates/rel_pos", (4, 2)) == "agents"
    assert leaf_motion("teammates/rel_pos", LeafSpec((4, 2), motion="fixed")) == "fixed"
    with pytest.raises(ValueError, match="span_floor"):
        normalisation_lipschitz("minmax", 0.0)


# ---------------------------------------------------------------------------- policy head
@pytest.mark.parametrize("conditioning", ["scale", "concat"])
def test_policy_weight_bound_exceeds_local_jacobians(conditioning):
    torch.manual_seed(0)
    k, f = 6, 8
    head = WeightConditionedHead(k, f, D, conditioning=conditioning).double()
    gen = torch.Generator().manual_seed(6)
    b = 512
    features = torch.sign(
        torch.randn(b, k, f, generator=gen, dtype=torch.float64)
    )  # |f_k| = sqrt(F)
    w = torch.distributions.Dirichlet(torch.ones(k, dtype=torch.float64)).sample((b,))
    jac_w = _jacobian(lambda x: head(features, x)[0], w)
    jac_f = _jacobian(lambda x: head(x.reshape(b, k, f), w)[0], features.flatten(1) * 0.5)
    w_ratio = policy_weight_lipschitz(head) / _norm_2_to_2(jac_w)
    f_ratio = policy_feature_lipschitz(head) / _norm_2_to_2(jac_f)
    # measured: weights 7.7 (scale) / 4.4 (concat), features 9.2 / 3.4 (scale's K w_k <= K is
    # loose at interior weights)
    assert 1.0 <= w_ratio < 15.0, w_ratio
    assert 1.0 <= f_ratio < 25.0, f_ratio


# ---------------------------------------------------------------------------- weight dynamics
def _random_weights(gen: torch.Generator, k: int = 3, mode: str = "full") -> OpinionDynamicsWeights:
    """A weight predictor with random parameters over their allowed ranges (float64)."""
    uniform = lambda lo, hi: float(lo + (hi - lo) * torch.rand((), generator=gen))  # noqa: E731
    module = OpinionDynamicsWeights(
        k,
        mode=mode,
        gain_a=uniform(0.1, 3.9),
        gain_b=uniform(0.1, 3.9),
        tau=uniform(0.06, 0.9),
        input_gain=uniform(0.5, 2.0),
    ).double()
    with torch.no_grad():
        for raw in (module.tau_raw, module.gain_a_raw, module.gain_b_raw, module.input_gain_raw):
            raw.add_(torch.randn(k, generator=gen, dtype=torch.float64))
    return module


def _graph(gen: torch.Generator, n: int) -> torch.Tensor:
    adjacency = torch.rand(n, n, generator=gen) < 0.5
    adjacency = adjacency | adjacency.T
    return adjacency & ~torch.eye(n, dtype=torch.bool)


def _xi(gen: torch.Generator, n: int, k: int) -> torch.Tensor:
    return _minmax(torch.rand(n, k, generator=gen, dtype=torch.float64))


def _x2_field(module, x1, xi, so_xi, mask, so_x):
    """ẋ2 as a function of ``x2`` alone (``x1``, Ξ and both attentions held)."""

    def field(x2: torch.Tensor) -> torch.Tensor:
        return module.vector_field(x1.expand_as(x2), x2, xi, so_xi, mask, so_x=so_x)[1]

    return field


def _xi_field(module, x1, x2, mask, so_x, shape):
    """ẋ2 (flattened) as a function of the flattened Ξ, with So_Ξ recomputed from it."""

    def field(flat: torch.Tensor) -> torch.Tensor:
        xi = flat.reshape(-1, *shape)
        so_xi = module.embedding_attention(xi, mask)
        return module.vector_field(x1, x2, xi, so_xi, mask, so_x=so_x)[1].flatten(1)

    return field


def test_embedding_coupling_exceeds_the_jacobian_of_the_vector_field():
    n, k, spread = 4, 3, 0.5
    worst = 0.0
    bound = math.inf
    for seed in range(8):
        gen = torch.Generator().manual_seed(seed)
        module = _random_weights(gen, k)
        mask = module.neighbourhood(torch.ones(n, n, dtype=torch.bool))
        box = module.input_gain.detach()
        xi = _xi(gen, n, k).unsqueeze(0)
        x1 = spread * torch.rand(1, n, k, generator=gen, dtype=torch.float64)
        x2 = -box * torch.ones(1, n, k, dtype=torch.float64)  # B - x2 = 2B: the worst case
        so_x = torch.softmax(torch.randn(1, n, n, generator=gen, dtype=torch.float64), -1)
        field = _xi_field(module, x1, x2, mask, so_x, (n, k))
        measured = _norm_inf_to_inf(_jacobian(field, xi.flatten(1)))
        bound = embedding_coupling(module, x1_spread=spread, embedding_norm_floor=1.0)
        assert measured <= bound
        worst = max(worst, measured / bound)
        # (B - x2) δΞ alone: 2 B
        direct = embedding_coupling(module, x1_spread=0.0, embedding_norm_floor=1.0)
        assert direct == pytest.approx(2 * float(box.max()))
    # measured: the largest local norm is 1/17 of the bound; the So_Ξ path (sigmoid' = 1/4, a
    # 50/50 softmax and aligned x1 at once) is not attained at random points
    assert worst > 1 / 30


def test_weight_output_bound_is_nearly_attained():
    gen = torch.Generator().manual_seed(7)
    module = OpinionDynamicsWeights(6).double()
    x2 = 4 * torch.randn(2048, 6, generator=gen, dtype=torch.float64)

    def mean(x: torch.Tensor) -> torch.Tensor:
        conc = module.concentration(x)
        return conc / conc.sum(-1, keepdim=True)

    with torch.no_grad():
        ratio = weight_output_lipschitz(module) / _norm_2_to_2(_jacobian(mean, x2))
    assert 1.0 <= ratio < 1.1  # measured 1.0003: softmax's 1/2 is attained at p = (1/2, 1/2, 0..)


def test_x2_log_norm_is_at_most_minus_tau():
    """∞-log-norm of ∂ẋ2/∂x2 with So_x held: max_i (J_ii + Σ_j |J_ij|) <= -min tau (tight)."""
    n, k = 5, 3
    for seed in range(6):
        gen = torch.Generator().manual_seed(seed)
        module = _random_weights(gen, k)
        mask = module.neighbourhood(_graph(gen, n))
        xi = _xi(gen, n, k)
        xi[:, int(module.tau.argmin())] = 0.0  # the slowest objective gets no extra damping
        so_xi = module.embedding_attention(xi, mask)
        so_x = module.state_attention(torch.rand(n, k, generator=gen, dtype=torch.float64), mask)
        x1 = torch.randn(n, k, generator=gen, dtype=torch.float64)
        box = module.input_gain.detach()
        x2 = 0.5 * (2 * torch.rand(n, k, generator=gen, dtype=torch.float64) - 1) * box
        field = _x2_field(module, x1, xi, so_xi, mask, so_x)
        flat_field = lambda flat, f=field: f(flat.reshape(-1, n, k)).flatten(1)  # noqa: E731
        jac = _jacobian(flat_field, x2.reshape(1, -1))[0]
        log_norm = float((jac.diagonal() + jac.abs().sum(-1) - jac.diagonal().abs()).max())
        assert log_norm == pytest.approx(-weight_contraction_rate(module), abs=1e-6)


def test_paper_f22_is_not_negative_definite_but_its_inf_log_norm_is_minus_tau():
    """The printed proof needs sym(F22) < 0; a row-stochastic, non-symmetric So_x breaks it."""
    tau, gain_a = 0.2, 2.0
    so_x = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)  # rows: convex combinations
    laplacian = torch.eye(2, dtype=torch.float64) - so_x
    sym = torch.linalg.eigvalsh((laplacian + laplacian.T) / 2)
    torch.testing.assert_close(
        sym, torch.tensor([-0.2071, 1.2071], dtype=torch.float64), atol=1e-4, rtol=0
    )
    f22 = -tau * torch.eye(2, dtype=torch.float64) - gain_a * laplacian  # Ξ = 0
    assert float(torch.linalg.eigvalsh((f22 + f22.T) / 2).max()) > 0  # 2-norm: expanding
    log_norm_inf = float((f22.diagonal() + f22.abs().sum(-1) - f22.diagonal().abs()).max())
    assert log_norm_inf == pytest.approx(-tau)  # ∞-norm: contracting at tau


def _step_x2(x1, x2, field, h: float, integrator: str, bound):
    """One substep of the x2 subsystem with ``x1`` held (module's RK4, or explicit Euler)."""
    if integrator == "rk4":
        return integrate_fixed_step(
            lambda _y1, y2: (torch.zeros_like(y2), field(y2)),
            x1, x2, dt=h, substeps=1, integrator="rk4", bound=bound,
        )[1]  # fmt: skip
    return (x2 + h * field(x2)).clamp(-bound, bound)


@torch.no_grad()
def _two_trajectories(seed: int, mode: str, attention: str, integrator: str, t_end: float = 5.0):
    """``(worst ratio of |δx2(t)|_∞ to e^{-λ t} |δx2(0)|_∞, observed rate / λ)`` for two x2 runs.

    ``x1`` is a common input (integrated along the first run). ``attention="held"`` feeds both
    runs the first run's So_x (the certificate's assumption), ``"own"`` lets each use its own.
    """
    n, k = 5, 3
    gen = torch.Generator().manual_seed(seed)
    module = _random_weights(gen, k, mode)
    mask = module.neighbourhood(_graph(gen, n))
    box = module.input_gain
    xi = _xi(gen, n, k)
    so_xi = module.embedding_attention(xi, mask)
    x1 = 0.3 * torch.randn(n, k, generator=gen, dtype=torch.float64)
    xa, xb = [(2 * torch.rand(n, k, generator=gen, dtype=torch.float64) - 1) * box for _ in "ab"]
    lam = weight_contraction_rate(module)
    h = module.dt if integrator == "rk4" else 0.02
    d0, worst = float((xa - xb).abs().max()), 0.0
    for step in range(round(t_end / h)):
        held = module.state_attention(xa, mask) if mode == "full" else so_xi
        own = None if (attention == "own" and mode == "full") else held
        field_a = _x2_field(module, x1, xi, so_xi, mask, held)
        field_b = _x2_field(module, x1, xi, so_xi, mask, own)
        x1_next = x1 + h * module.vector_field(x1, xa, xi, so_xi, mask, so_x=held)[0]
        xa = _step_x2(x1, xa, field_a, h, integrator, box)
        xb = _step_x2(x1, xb, field_b, h, integrator, box)
        x1 = x1_next
        gap = float((xa - xb).abs().max())
        worst = max(worst, gap / (d0 * math.exp(-lam * (step + 1) * h)))
    observed = -math.log(max(gap / d0, 1e-300)) / t_end
    return worst, observed / lam


@pytest.mark.parametrize(
    ("mode", "integrator"), [("no_clust", "euler"), ("full", "euler"), ("full", "rk4")]
)
def test_two_x2_trajectories_converge_at_least_at_the_certified_rate(mode, integrator):
    results = [_two_trajectories(seed, mode, "held", integrator) for seed in range(5)]
    assert max(worst for worst, _ in results) <= 1.0 + 1e-9  # measured 0.80-0.997
    # the slowest of these random cases decays at 1.2-1.7 x min tau over 5 time units (the
    # exact worst case, e^{-tau t}, is the next test)
    assert min(rate for _, rate in results) < 2.0


@torch.no_grad()
def test_consensus_perturbation_of_the_slowest_objective_decays_exactly_at_tau():
    """δx2 = c 1 on the objective with the smallest tau and Ξ = 0 there: |δx2| = c e^{-tau t}."""
    n, k = 4, 3
    gen = torch.Generator().manual_seed(9)
    module = _random_weights(gen, k)
    mask = module.neighbourhood(_graph(gen, n))
    slow = int(module.tau.argmin())
    xi = _xi(gen, n, k)
    xi[:, slow] = 0.0
    so_xi = module.embedding_attention(xi, mask)
    x1 = torch.zeros(n, k, dtype=torch.float64)
    xa = 0.1 * torch.rand(n, k, generator=gen, dtype=torch.float64)
    xb = xa.clone()
    xb[:, slow] += 0.05
    field = _x2_field(module, x1, xi, so_xi, mask, module.state_attention(xa, mask))
    for _ in range(100):
        xa, xb = (_step_x2(x1, y, field, 0.01, "rk4", module.input_gain) for y in (xa, xb))
    lam = weight_contraction_rate(module)
    assert float((xb - xa).abs().max()) == pytest.approx(0.05 * math.exp(-lam * 1.0), rel=1e-6)


def test_state_dependent_attention_is_outside_the_certificate():
    """With each run's own So_x (the nonlinear model) the rate can fail: why So_x is an input."""
    worst = [_two_trajectories(seed, "full", "own", "euler")[0] for seed in (10, 27, 28)]
    assert min(worst) > 1.3  # measured 1.45, 1.48, 1.52: the gap exceeds e^{-λ t} |δx2(0)|


def test_no_sync_has_no_weight_subsystem():
    with pytest.raises(ValueError, match="no_sync"):
        weight_contraction_rate(OpinionDynamicsWeights(3, mode="no_sync"))


# ---------------------------------------------------------------------------- PD agents
@pytest.mark.parametrize(("kp", "kd", "eps", "dim"), [(7.0, 5.0, EPSILON, 2), (3.0, 1.5, 0.2, 3)])
def test_appendix_algebra_of_the_pd_metric(kp, kd, eps, dim):
    a, m = pd_system_matrix(kp, kd, dim), contraction_metric(kp, kd, eps, dim)
    eye = torch.eye(dim, dtype=torch.float64)
    expected = torch.block_diag(-2 * eps * kp * eye, -2 * (kd - eps) * eye)
    torch.testing.assert_close(a.T @ m + m @ a, expected, rtol=0, atol=1e-12)
    assert pd_contraction_rate(kp, kd, eps).paper == min(eps * kp, kd - eps)


def test_pd_trajectories_contract_at_the_metric_rate_and_it_is_attained_at_first():
    kp, kd = 7.0, 5.0
    rate = pd_contraction_rate(kp, kd)
    a, m = pd_system_matrix(kp, kd), contraction_metric(kp, kd)
    m_norm = lambda x: float(torch.sqrt(x @ m @ x))  # noqa: E731
    gen = torch.Generator().manual_seed(10)
    for _ in range(20):
        delta = torch.randn(2, generator=gen, dtype=torch.float64)
        for t in (0.01, 0.1, 1.0, 5.0):
            moved = torch.linalg.matrix_exp(a * t) @ delta
            assert m_norm(moved) <= math.exp(-rate.metric * t) * m_norm(delta) * (1 + 1e-12)
    # the slowest direction at t = 0: the generalised eigenvector of (AᵀM + MA, M)
    chol = torch.linalg.cholesky(m)
    inv = torch.linalg.inv(chol)
    _, vectors = torch.linalg.eigh(inv @ (a.T @ m + m @ a) @ inv.T)
    slow = inv.T @ vectors[:, -1]
    t = 1e-4
    moved = torch.linalg.matrix_exp(a * t) @ slow
    initial = -math.log(m_norm(moved) / m_norm(slow)) / t
    assert initial == pytest.approx(rate.metric, rel=1e-3)
    # the Appendix's rate, min(eps kp, kd - eps), is a rate of the energy in the 2-norm only
    assert rate.paper / rate.metric == pytest.approx(7.25, rel=1e-3)  # = λ_max(M) here


def test_bad_pd_parameters_are_named():
    with pytest.raises(ValueError, match="epsilon"):
        pd_contraction_rate(7.0, 5.0, epsilon=6.0)
    with pytest.raises(ValueError, match="kp"):
        pd_contraction_rate(-1.0, 5.0)


# ---------------------------------------------------------------------------- small gain
REGION = Region(span_floor=0.2, x1_spread=0.05)


def _scaled(modules, factor: float):
    """A copy of ``modules`` whose policy mean rows are scaled by ``factor`` (L_w and the feedback scale)."""
    scaled = copy.deepcopy(modules)
    last = scaled.networks.head.net[-1]
    with torch.no_grad():
        last.weight[: last.out_features // 2] *= factor
    return scaled


def _comparison_matrix_contracts(cert) -> bool:
    """Independent check: the small-gain comparison matrix is Hurwitz."""
    matrix = torch.tensor(
        [
            [-cert.weight_rate_per_second, cert.agents_to_weights],
            [cert.weights_to_agents, -cert.agent_rate],
        ],
        dtype=torch.float64,
    )
    return bool(torch.linalg.eigvals(matrix).real.max() < 0)


@pytest.mark.parametrize("feedback", [True, False])
def test_verdict_flips_where_the_margin_changes_sign(feedback):
    env = ResourceAssignmentEnv(num_envs=1, seed=0)
    base = certify(_small_modules(env), env, region=REGION, policy_feedback=feedback)
    assert not base.verdict and base.margin < 0
    # margin(s) = λ (α - s fb) - γ_wz s γ_zw is linear in the scale s of the policy mean: its root
    lam = base.weight_rate_per_second
    root = (lam * base.pd_rate) / (
        lam * base.policy_feedback + base.agents_to_weights * base.weights_to_agents
    )
    for factor, expected in ((0.5 * root, True), (2.0 * root, False)):
        cert = certify(
            _scaled(_small_modules(env), factor), env, region=REGION, policy_feedback=feedback
        )
        assert cert.verdict is expected
        assert (cert.margin > 0) is expected
        assert (cert.closed_loop_rate > 0) is expected
        assert _comparison_matrix_contracts(cert) is expected
        assert cert.weights_to_agents == pytest.approx(factor * base.weights_to_agents, rel=1e-9)


def test_small_gain_rate_is_the_comparison_matrix_eigenvalue():
    for lam, alpha, g1, g2 in [(4.0, 0.05, 0.1, 0.3), (1.0, 2.0, 3.0, 0.5), (0.5, 0.5, 0.0, 9.0)]:
        eig = torch.linalg.eigvals(torch.tensor([[-lam, g1], [g2, -alpha]], dtype=torch.float64))
        assert small_gain_rate(lam, alpha, g1, g2) == pytest.approx(-float(eig.real.max()))


def test_certificate_of_a_fresh_resource_policy():
    env = ResourceAssignmentEnv(num_envs=1, seed=0)
    modules = _small_modules(env)
    cert = certify(modules, env.scenario, region=REGION)
    summary = cert.summary()
    json.dumps(summary)
    assert all(isinstance(v, float) and math.isfinite(v) for v in summary.values())
    assert cert.weight_rate == pytest.approx(float(modules.weights.tau.detach().min()))
    assert cert.time_scale == pytest.approx(0.25 * 4 / 0.05)
    assert cert.pd_rate_paper == pytest.approx(0.35)
    assert cert.normalisation_lipschitz == pytest.approx(2 / REGION.span_floor)
    assert cert.margin == pytest.approx(
        cert.weight_rate_per_second * cert.agent_rate
        - cert.agents_to_weights * cert.weights_to_agents
    )
    assert cert.verdict is False and summary["verdict"] == 0.0
    with pytest.raises(ValueError, match="region="):
        certify(modules, env.scenario)
    with pytest.raises(ValueError, match="no_sync"):
        certify(_small_modules(env, mode="no_sync"), env, region=REGION)
    with pytest.raises(ValueError, match="PD dynamics"):
        certify(modules, object(), region=REGION)


def test_measured_region_of_a_short_rollout():
    env = ResourceAssignmentEnv(num_envs=2, seed=0)
    modules = _small_modules(env)
    region = measure_region(modules, env, steps=3)
    assert region.span_floor > 0 and region.x1_spread >= 0
    cert = certify(modules, env, region_steps=3)  # measures its own region (a new rollout)
    assert cert.span_floor > 0 and cert.x1_spread >= 0


def test_certify_refuses_a_relative_head():
    """Theorem 2's loop tracks absolute references; a relative head's closed loop is not covered."""
    from cimorl.envs import ResourceAssignmentEnv
    from cimorl.modules import make_resource_modules
    from cimorl.stability import Region, certify

    env = ResourceAssignmentEnv(num_envs=2, seed=0)
    modules = make_resource_modules(env, head_kwargs={"reference": "relative"})
    with pytest.raises(ValueError, match="reference is 'relative'"):
        certify(modules, env, region=Region(span_floor=0.5, x1_spread=0.1))
