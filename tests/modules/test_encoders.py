"""Set encoders (DeepSets and lean): shapes, masked-entry invariance, permutation invariance and equivariance."""

from __future__ import annotations

import pytest
import torch

from cimorl.envs import ResourceAssignmentEnv, ResourceAssignmentScenario
from cimorl.modules import (
    LEAN_ENCODERS,
    AttackDefendEncoder,
    DeepSet,
    FlatEncoder,
    LeanAttackDefendEncoder,
    LeanResourceEncoder,
    ResourceEncoder,
    encoder_variant,
    normalise_embedding,
)
from cimorl.stability import encoder_lipschitz, encoder_scores

RESOURCE = {"deepsets": ResourceEncoder, "lean": LeanResourceEncoder}
ATTACK = {"deepsets": AttackDefendEncoder, "lean": LeanAttackDefendEncoder}
KINDS = pytest.mark.parametrize("kind", ["deepsets", "lean"])


def test_deepset_ignores_masked_entries_and_order():
    torch.manual_seed(0)
    for phi in (DeepSet(3, 8), DeepSet(3, 8, hidden=(), readout=False)):
        x = torch.randn(4, 6, 3)
        mask = torch.rand(4, 6) > 0.4
        out = phi(x, mask)
        garbage = torch.where(mask.unsqueeze(-1), x, torch.randn_like(x) * 1e3)
        assert torch.equal(phi(garbage, mask), out)
        perm = torch.randperm(6)
        assert torch.allclose(phi(x[:, perm], mask[:, perm]), out, atol=1e-6)
        # an empty set is a fixed point, not NaN
        empty = phi(x, torch.zeros(4, 6, dtype=torch.bool))
        assert torch.isfinite(empty).all() and torch.allclose(empty, empty[:1].expand(4, -1))


def _direct(phi: DeepSet, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """The same DeepSet evaluated element by element (no deduplication)."""
    phi.dedupe = False
    try:
        return phi(x, mask)
    finally:
        phi.dedupe = True


@pytest.mark.parametrize("readout", [True, False], ids=["phi2", "no-phi2"])
@pytest.mark.parametrize("masked", [False, True], ids=["all", "masked"])
def test_scalar_sets_through_their_distinct_values_are_the_same_function(readout, masked):
    torch.manual_seed(0)
    phi = DeepSet(1, 8, hidden=(16,), readout=readout)
    x = torch.randint(0, 5, (40, 6, 3, 1)).float() / 4  # 5 distinct values, repeated sets
    mask = torch.rand(40, 6, 3) > 0.3 if masked else None
    n_rows = []
    phi.phi1.register_forward_hook(lambda m, args, out: n_rows.append(args[0].shape[0]))
    out = phi(x, mask)
    assert n_rows == [5]  # φ1 ran on the distinct values only
    torch.testing.assert_close(out, _direct(phi, x, mask), rtol=0, atol=1e-6)
    # the gradients of φ1 and φ2's parameters are those of the direct computation
    grads = torch.autograd.grad(out.square().sum(), list(phi.parameters()))
    ref = torch.autograd.grad(_direct(phi, x, mask).square().sum(), list(phi.parameters()))
    for g, r in zip(grads, ref, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-5, atol=1e-5)
    # exactly invariant to the order of a set's entries, and masked entries do not count
    perm = torch.randperm(3)
    assert torch.equal(phi(x[:, :, perm], None if mask is None else mask[:, :, perm]), out)
    if masked:
        assert torch.equal(phi(torch.where(mask.unsqueeze(-1), x, 7.0), mask), out)
        one = mask[:1]  # a mask that broadcasts over the batch, as the direct path allows
        torch.testing.assert_close(phi(x, one), _direct(phi, x, one), rtol=0, atol=1e-6)


def test_mostly_distinct_or_huge_scalar_sets_are_still_exact():
    torch.manual_seed(0)
    phi = DeepSet(1, 4, hidden=(8,))
    continuous = torch.randn(30, 3, 1)  # every value distinct: computed directly
    assert torch.equal(phi(continuous), _direct(phi, continuous, None))
    # 300 distinct values over sets of 8: mixed-radix keys would pass 2^62 and are renumbered
    big = torch.randint(0, 300, (2000, 8, 1)).float()
    torch.testing.assert_close(phi(big), _direct(phi, big, None), rtol=0, atol=1e-5)
    # few entries, none, and under vmap (no rule for torch.unique): the direct computation
    small = torch.randint(0, 3, (4, 6, 3, 1)).float()
    assert small.numel() < phi.dedupe_min_entries
    assert torch.equal(phi(small), _direct(phi, small, None))
    phi.dedupe_min_entries = 0
    assert phi(torch.zeros(5, 0, 1)).shape == (5, 4)
    rows = []
    handle = phi.phi1.register_forward_hook(lambda m, args, out: rows.append(args[0].shape[:-1]))
    with pytest.MonkeyPatch.context() as patch:  # what torch.compile traces: no dynamic sizes
        patch.setattr(torch.compiler, "is_compiling", lambda: True)
        phi(small)
    handle.remove()
    assert rows == [small.shape[:-1]]
    x = small
    torch.testing.assert_close(torch.vmap(phi)(x), _direct(phi, x, None), rtol=0, atol=1e-6)


def test_minmax_embedding_in_unit_interval_and_flat_when_equal():
    raw = torch.tensor([[1.0, 3.0, 2.0], [5.0, 5.0, 5.0]])
    xi = normalise_embedding(raw)
    assert xi[0].tolist() == [0.0, 1.0, 0.5]
    assert xi[1].tolist() == [0.0, 0.0, 0.0]
    assert torch.allclose(normalise_embedding(raw, "softmax").sum(-1), torch.ones(2))
    with pytest.raises(ValueError, match="normalisation"):
        normalise_embedding(raw, "zscore")


def _resource_obs(n_envs=3, **kw):
    env = ResourceAssignmentEnv(num_envs=n_envs, seed=0, **kw)
    td = env.reset()
    for _ in range(3):
        td = env.rand_step(td)["next"]
    return td


@KINDS
def test_resource_encoder_shapes_and_range(kind):
    torch.manual_seed(0)
    td = _resource_obs()
    enc = RESOURCE[kind](dim=2, features=16).as_module()
    out = enc(td)
    assert out["agents", "features"].shape == (3, 5, 6, 16)
    xi = out["agents", "embedding"]
    assert xi.shape == (3, 5, 6) and (xi >= 0).all() and (xi <= 1).all()


@KINDS
def test_resource_encoder_invisible_teammates_do_not_matter(kind):
    torch.manual_seed(0)
    td = _resource_obs(sensing_radius=0.3)
    enc = RESOURCE[kind](dim=2).as_module()
    base = enc(td.clone())
    poked = td.clone()
    mask = poked["agents", "observation", "teammates", "mask"]
    rel = poked["agents", "observation", "teammates", "rel_pos"]
    poked["agents", "observation", "teammates", "rel_pos"] = torch.where(
        mask.unsqueeze(-1), rel, torch.randn_like(rel)
    )
    assert (~mask).any()
    assert torch.equal(enc(poked)["agents", "features"], base["agents", "features"])


@KINDS
def test_resource_encoder_equivariant_in_agents_and_scales_to_other_sizes(kind):
    torch.manual_seed(0)
    td = _resource_obs()
    enc = RESOURCE[kind](dim=2).as_module()
    perm = torch.tensor([3, 0, 4, 1, 2])
    obs = td["agents"]
    out = enc(td.clone())["agents", "features"]
    permuted = td.clone()
    permuted["agents"] = obs[:, perm]
    assert torch.allclose(enc(permuted)["agents", "features"], out[:, perm], atol=1e-6)
    # the same parameters run with 3 consumers and 7 agents (shared g over objectives)
    other = _resource_obs(n_agents=7, n_consumers=3)
    assert enc(other)["agents", "features"].shape == (3, 7, 5, 32)


@KINDS
def test_resource_encoder_invariant_to_teammate_order_equivariant_in_consumers(kind):
    torch.manual_seed(0)
    enc = RESOURCE[kind](dim=2)
    obs = _resource_obs()["agents", "observation"]
    args = [obs[k] for k in enc.observation_keys]
    vel, pos, c_rel, res, m_rel, m_mask = args
    features, xi = enc(*args)
    mates = torch.tensor([2, 0, 3, 1])
    f_mates, _ = enc(vel, pos, c_rel, res, m_rel[..., mates, :], m_mask[..., mates])
    assert torch.allclose(f_mates, features, atol=1e-6)
    consumers = torch.tensor([1, 3, 0, 2])
    f_cons, xi_cons = enc(vel, pos, c_rel[..., consumers, :], res[..., consumers, :], m_rel, m_mask)
    order = torch.cat([consumers, torch.tensor([4, 5])])  # delivery k, then collision, connectivity
    assert torch.allclose(f_cons, features[..., order, :], atol=1e-6)
    assert torch.allclose(xi_cons, xi[..., order], atol=1e-6)


def _attack_inputs(gen: torch.Generator, batch=4, n=3, teams=3, d=2):
    """Random AttackDefendEncoder inputs with random masks (some entries hidden)."""
    mate_mask = torch.rand(batch, n, n - 1, generator=gen) < 0.6
    opp_mask = torch.rand(batch, n, teams - 1, n, generator=gen) < 0.6
    return [
        torch.randn(batch, n, d, generator=gen),
        torch.randn(batch, n, d, generator=gen),
        torch.randn(batch, n, teams, d, generator=gen),
        torch.randn(batch, n, n - 1, d, generator=gen),
        mate_mask,
        torch.randn(batch, n, teams - 1, n, d, generator=gen),
        opp_mask,
    ]


@KINDS
@pytest.mark.parametrize("intruders", [False, True])
def test_attack_defend_encoder_masks_and_permutations(kind, intruders):
    torch.manual_seed(0)
    enc = ATTACK[kind](dim=2, features=16, intruders=intruders)
    vel, pos, safe, m_rel, m_mask, o_rel, o_mask = _attack_inputs(torch.Generator().manual_seed(0))
    features, xi = enc(vel, pos, safe, m_rel, m_mask, o_rel, o_mask)
    assert features.shape == (4, 3, 3, 16) and xi.shape == (4, 3, 3)
    # what an agent cannot see does not matter
    noise = lambda x, m: torch.where(m.unsqueeze(-1), x, 1e3 * torch.randn_like(x))  # noqa: E731
    poked = enc(vel, pos, safe, noise(m_rel, m_mask), m_mask, noise(o_rel, o_mask), o_mask)
    assert (~m_mask).any() and (~o_mask).any() and torch.equal(poked[0], features)
    # teammates and the agents of one opponent team are sets
    mates, agents = torch.tensor([1, 0]), torch.tensor([2, 0, 1])
    shuffled = enc(
        vel, pos, safe, m_rel[..., mates, :], m_mask[..., mates], o_rel[..., agents, :],
        o_mask[..., agents],
    )  # fmt: skip
    assert torch.allclose(shuffled[0], features, atol=1e-5)
    # opponent teams (and their homes) are rows of one g_attack: swapping them swaps the rows
    swap = torch.tensor([1, 0])
    safe_swapped = torch.cat([safe[..., swap, :], safe[..., 2:, :]], -2)
    teams = enc(vel, pos, safe_swapped, m_rel, m_mask, o_rel[..., swap, :, :], o_mask[..., swap, :])
    order = torch.tensor([1, 0, 2])
    assert torch.allclose(teams[0], features[..., order, :], atol=1e-5)


@KINDS
def test_the_intruders_defence_set_sees_where_each_opponent_is_from_home(kind):
    """With ``intruders`` each defence-set element is [p_i - p_j, p_j - ds_s]: moving the home
    while every p_i - p_j stays changes the defence features (the Appendix's set cannot see it:
    its defence row changes only through the p_i - ds_s column), and the set's φ1 reads exactly
    the opponent's offset from the home."""
    torch.manual_seed(0)
    args = _attack_inputs(torch.Generator().manual_seed(1))
    vel, pos, safe, m_rel, m_mask, o_rel, o_mask = args
    moved = safe.clone()
    moved[..., -1, :] += 0.3  # the own home moves; the agents and opponents do not
    plain = ATTACK[kind](dim=2, features=16)
    seen = ATTACK[kind](dim=2, features=16, intruders=True)
    m = o_rel.shape[-3]
    for enc, sees in ((plain, False), (seen, True)):
        phi = []
        hook = enc.all_opponents.register_forward_hook(lambda _m, _i, out, p=phi: p.append(out))
        enc(vel, pos, safe, m_rel, m_mask, o_rel, o_mask)
        enc(vel, pos, moved, m_rel, m_mask, o_rel, o_mask)
        hook.remove()
        assert torch.equal(phi[0], phi[1]) is not sees  # only the intruders set moves with it
    # its elements: the offset from the agent, then from the home, p_j - ds_s
    inputs = []
    hook = seen.all_opponents.phi1.register_forward_hook(lambda _m, i, _o: inputs.append(i[0]))
    seen(vel, pos, safe, m_rel, m_mask, o_rel, o_mask)
    hook.remove()
    x = inputs[0].reshape(*o_mask.shape[:2], -1, 4)  # [B, n, (T-1) n, 2d]
    opp_pos = pos[..., None, None, :] - o_rel  # p_j
    home = pos - safe[..., m, :]  # ds_s
    from_home = (opp_pos - home[..., None, None, :]).flatten(-3, -2)
    assert torch.allclose(x[..., :2], o_rel.flatten(-3, -2))
    assert torch.allclose(x[..., 2:], from_home, atol=1e-6)


def test_encoder_options_reach_the_encoder_and_unknown_ones_are_named():
    from cimorl.envs import AttackDefendEnv, ResourceAssignmentEnv
    from cimorl.modules import make_modules

    env = AttackDefendEnv(num_envs=2, seed=0, n_teams=2, n_agents=2)
    for kind in ("deepsets", "lean"):
        modules = make_modules(env, encoder_kind=kind, encoder_options={"intruders": True})
        encoder = modules["team_0"].encoder.module
        assert encoder.intruders and encoder.all_opponents.phi1[0].in_features == 4
    with pytest.raises(ValueError, match=r"ResourceEncoder refused.*options are \[.*readout"):
        make_modules(ResourceAssignmentEnv(num_envs=2, seed=0), encoder_options={"intruders": 1})
    with pytest.raises(ValueError, match="intruders must be true or false"):
        AttackDefendEncoder(intruders="yes")


def _double(x: torch.Tensor) -> torch.Tensor:
    """Floating leaves in float64, masks kept boolean."""
    return x.double() if x.is_floating_point() else x


def _reference_resource(enc: ResourceEncoder, vel, pos, c_rel, res, m_rel, m_mask):
    """The Appendix formula as first written: every g on the full concatenated row."""
    k = c_rel.shape[-2]
    phi_s = enc.teammates(m_rel, m_mask)
    phi_k = enc.resources(res.unsqueeze(-1))
    own = torch.cat([vel, pos, phi_s], -1)
    rows = torch.cat([c_rel, phi_k, own.unsqueeze(-2).expand(*own.shape[:-1], k, -1)], -1)
    parts = [enc.deliver.g(rows), enc.collision.g(own.unsqueeze(-2))]
    parts.append(enc.connectivity.g(own.unsqueeze(-2)))
    return torch.cat(parts, -2)


def _reference_attack(enc: AttackDefendEncoder, vel, pos, safe, m_rel, m_mask, o_rel, o_mask):
    m = o_rel.shape[-3]
    phi_s = enc.teammates(m_rel, m_mask)
    phi_m = enc.opponent_team(o_rel, o_mask)
    phi_all = enc.all_opponents(o_rel.flatten(-3, -2), o_mask.flatten(-2))
    own = torch.cat([vel, pos, phi_s], -1)
    rows = torch.cat(
        [safe[..., :m, :], phi_m, own.unsqueeze(-2).expand(*own.shape[:-1], m, -1)], -1
    )
    defend = torch.cat([safe[..., m, :], phi_all, own], -1).unsqueeze(-2)
    return torch.cat([enc.attack.g(rows), enc.defend.g(defend)], -2)


@KINDS
def test_split_first_layer_matches_the_concatenated_formula(kind):
    torch.manual_seed(0)
    enc = RESOURCE[kind](dim=2).double()
    obs = _resource_obs()["agents", "observation"]
    args = [_double(obs[k]) for k in enc.observation_keys]
    features, _ = enc(*args)
    assert torch.allclose(features, _reference_resource(enc, *args), atol=1e-12)
    enc = ATTACK[kind](dim=2).double()
    args = [_double(x) for x in _attack_inputs(torch.Generator())]
    features, _ = enc(*args)
    assert torch.allclose(features, _reference_attack(enc, *args), atol=1e-12)
    with pytest.raises(ValueError, match="input columns"):
        enc.attack(torch.zeros(1, 2, 3), torch.zeros(1, 4))


@KINDS
def test_delivery_head_multiplies_each_distinct_resource_set_once(kind):
    """Φ_k through g_deliver's first layer per distinct set: the concatenated formula's values and gradients."""
    torch.manual_seed(0)
    enc = RESOURCE[kind](dim=2)
    obs = _resource_obs(n_envs=32)["agents", "observation"]
    args = [obs[k] for k in enc.observation_keys]
    assert args[3].numel() >= enc.resources.dedupe_min_entries  # the distinct-values path
    projected = []
    hook = enc.resources.phi1.register_forward_hook(lambda m, a, out: projected.append(out.shape))
    features, _ = enc(*args)
    hook.remove()
    assert projected[0][0] < args[3].numel() // 4  # φ1 ran on distinct values only
    reference = _reference_resource(enc, *args)
    torch.testing.assert_close(features, reference, rtol=0, atol=2e-6)
    params = list(enc.parameters())
    grads = torch.autograd.grad(features.square().sum(), params, allow_unused=True)
    expected = torch.autograd.grad(reference.square().sum(), params, allow_unused=True)
    for g, e in zip(grads, expected, strict=True):
        assert (g is None) == (e is None)
        if g is not None:
            torch.testing.assert_close(g, e, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("size", [4, 64], ids=["direct", "distinct"])
def test_deepset_projection_is_the_product_with_phi(size):
    torch.manual_seed(0)
    phi = DeepSet(1, 8, hidden=(16,))
    x = torch.randint(0, 4, (size, 5, 3, 1)).float()
    mask = torch.rand(size, 5, 3) > 0.2
    a = torch.randn(6, 8)
    torch.testing.assert_close(
        phi(x, mask, project=a), torch.nn.functional.linear(phi(x, mask), a), rtol=0, atol=1e-5
    )
    with pytest.raises(ValueError, match=r"project must have shape \[H, 8\]"):
        phi(x, mask, project=torch.randn(6, 7))
    head = RESOURCE["deepsets"](dim=2).deliver
    with pytest.raises(ValueError, match="pre-multiplied"):
        head(torch.zeros(1, 4, 2), torch.zeros(1, 36), pre=torch.zeros(1, 4, 32), pre_columns=31)
    with pytest.raises(ValueError, match="pre and pre_columns go together"):
        head(torch.zeros(1, 4, 34), torch.zeros(1, 36), pre_columns=32)


def test_lean_encoders_are_far_smaller():
    for deep, lean in (
        (ResourceEncoder, LeanResourceEncoder),
        (AttackDefendEncoder, ATTACK["lean"]),
    ):
        size = lambda cls: sum(p.numel() for p in cls(dim=2).parameters())  # noqa: E731
        assert size(lean) * 4 < size(deep), (lean.__name__, size(lean), size(deep))


def test_lipschitz_bound_holds_for_the_lean_layout():
    """The Sec. VI bound (``cimorl.stability``) covers the lean layout: it exceeds local Jacobians."""
    torch.manual_seed(0)
    enc = LeanResourceEncoder(dim=2).double()
    leaves = ResourceAssignmentScenario().observation_leaves
    bound = encoder_lipschitz(enc, {k: v.shape for k, v in leaves.items()})
    obs = _resource_obs(n_envs=16)["agents", "observation"]
    args = [_double(obs[k][:, :1]) for k in enc.observation_keys]  # one agent per env
    moving = [0, 1, 2, 4]  # velocity, position, consumer and teammate positions
    sizes = [args[i][0].numel() for i in moving]

    def features(flat: torch.Tensor) -> torch.Tensor:  # [B, S] -> [B, K F]
        inputs = list(args)
        for i, part in zip(moving, flat.split(sizes, -1), strict=True):
            inputs[i] = part.reshape(args[i].shape)
        return encoder_scores(enc, *inputs)[0].flatten(1)

    x = torch.cat([args[i].flatten(1) for i in moving], -1)
    jac = torch.autograd.functional.jacobian(features, x, vectorize=True)  # [B, KF, B, S]
    per_env = torch.stack([jac[b, :, b] for b in range(x.shape[0])])
    norms = torch.linalg.matrix_norm(per_env, 2)
    assert (norms > 0).all() and float(norms.max()) <= bound.features


def test_encoder_variant_maps_to_lean_and_refuses_unknown():
    assert all(encoder_variant(deep, "lean") is lean for deep, lean in LEAN_ENCODERS.items())
    assert encoder_variant(ResourceEncoder) is ResourceEncoder
    assert encoder_variant(LeanResourceEncoder, "lean") is LeanResourceEncoder
    assert encoder_variant(FlatEncoder, "lean") is FlatEncoder  # one MLP, no sets

    class Custom(torch.nn.Module):
        pass

    with pytest.raises(ValueError, match="Custom has no lean variant"):
        encoder_variant(Custom, "lean")
    with pytest.raises(ValueError, match=r"model.encoder must be one of \['deepsets', 'lean'\]"):
        encoder_variant(ResourceEncoder, "transformer")


def test_flat_encoder():
    enc = FlatEncoder(36, 6, features=8).as_module()
    from tensordict import TensorDict

    td = TensorDict({"agents": TensorDict({"observation": torch.randn(2, 5, 36)}, [2, 5])}, [2])
    out = enc(td)
    assert out["agents", "features"].shape == (2, 5, 6, 8)
    assert out["agents", "embedding"].shape == (2, 5, 6)
