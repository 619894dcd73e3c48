"""The PPO loss's own helpers: the masked reduction (TorchRL's semantics), the per-sample terms,
the keys under a group."""

from __future__ import annotations

import pytest
import torch
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from cimorl.objectives.ppo_keys import PPOKeys, group_defaults
from cimorl.objectives.ppo_terms import (
    critic_distance,
    expert_distance,
    masked_reduce,
    policy_entropy,
)


def test_the_masked_reduction_counts_only_the_entries_in_play():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 4, 5, generator=g)
    mask = torch.rand(3, 4, 5, generator=g) > 0.4
    torch.testing.assert_close(masked_reduce(x, "mean", mask), x[mask].mean())
    torch.testing.assert_close(masked_reduce(x, "sum", mask), x[mask].sum())
    assert masked_reduce(x, "mean") == x.mean() and masked_reduce(x, "sum") == x.sum()
    assert masked_reduce(x, "sum", mask.float()) == masked_reduce(x, "sum", mask)  # 0/1 floats
    # a broadcast mask would divide the mean by the mask's count, not the entries': refused
    with pytest.raises(ValueError, match=r"mask must have the shape of the values \[3, 4, 5\]"):
        masked_reduce(x, "mean", mask[..., :1])


def test_the_masked_reduction_keeps_torchrls_semantics_at_the_edges():
    x = torch.tensor([1.0, float("inf")])
    nothing = torch.zeros(2, dtype=torch.bool)
    assert masked_reduce(torch.ones(2), "sum", nothing) == 0.0
    assert masked_reduce(torch.ones(2), "mean", nothing).isnan()  # 0 / 0
    # a masked-out non-finite entry still propagates (x * 0), as in TorchRL's _reduce
    assert masked_reduce(x, "sum", torch.tensor([True, False])).isnan()
    with pytest.raises(ValueError, match=r"reduction must be one of \('mean', 'sum'\), got 'max'"):
        masked_reduce(x, "max")


def test_the_per_sample_terms_sum_over_the_feature_dim_and_reach_only_the_actor():
    loc = torch.zeros(2, 3, 2, requires_grad=True)
    scale = torch.ones(2, 3, 2, requires_grad=True)
    expert_loc = torch.full((2, 3, 2), 1.0, requires_grad=True)
    expert_scale = torch.full((2, 3, 2), 0.5, requires_grad=True)
    d = expert_distance(expert_loc, expert_scale, loc, scale)
    assert d.shape == (2, 3)
    torch.testing.assert_close(d, torch.full((2, 3), 2 * 1.0 + 2 * 0.25))
    d.sum().backward()
    assert expert_loc.grad is None and expert_scale.grad is None and loc.grad is not None
    mean_only = expert_distance(expert_loc, expert_scale, loc, scale, imitate="mean")
    torch.testing.assert_close(mean_only, torch.full((2, 3), 2 * 1.0))  # no sigma term
    with pytest.raises(ValueError, match="imitate must be one of"):
        expert_distance(expert_loc, expert_scale, loc, scale, imitate="scale")
    pred, target = torch.zeros(2, 3, 4), torch.full((2, 3, 4), 2.0)
    torch.testing.assert_close(critic_distance(pred, target, "l2"), torch.full((2, 3), 16.0))
    torch.testing.assert_close(critic_distance(pred, target, "l1"), torch.full((2, 3), 8.0))


def test_the_entropy_falls_back_to_a_sample_estimate_without_a_closed_form():
    base = Normal(torch.zeros(4), torch.ones(4))
    torch.testing.assert_close(policy_entropy(base), base.entropy())
    squashed = TransformedDistribution(base, [TanhTransform()])
    torch.manual_seed(0)
    estimate = policy_entropy(squashed)
    assert estimate.shape == (4,) and torch.isfinite(estimate).all()


def test_the_keys_move_under_the_group_but_done_and_terminated():
    keys = group_defaults(PPOKeys, ("teams", "red"))
    assert keys["advantage"] == ("teams", "red", "advantage")
    assert keys["agent_mask"] == ("teams", "red", "mask")
    assert keys["done"] == "done" and keys["terminated"] == "terminated"
    assert set(keys) == set(PPOKeys.__dataclass_fields__)
