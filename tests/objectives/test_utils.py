"""Tests of cimorl.objectives.utils: archive_values and keep_out_of_state_dict."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from cimorl.objectives import ParetoArchive, archive_values, keep_out_of_state_dict


def _batch(values: torch.Tensor, mask: torch.Tensor | None = None) -> TensorDict:
    agents = {"state_value": values}
    if mask is not None:
        agents["mask"] = mask
    b = values.shape[:-2]
    return TensorDict({"agents": TensorDict(agents, values.shape[:-1])}, b)


def test_archive_values_inserts_an_evenly_strided_subsample():
    values = torch.arange(2 * 3 * 4 * 2, dtype=torch.float32).reshape(2, 3, 4, 2)  # [B, T, N, K]
    values[..., 1] = -values[..., 1]  # a trade-off: every vector is non-dominated
    archive = ParetoArchive(2, num_weights=4)
    kept = archive_values(_batch(values), archive, ("agents", "state_value"), points=5)
    flat = values.reshape(-1, 2)  # 24 vectors: rows 0, 6, 12, 17, 23 (linspace, rounded)
    expected = flat[torch.linspace(0, 23, 5).round().long()]
    assert kept.tolist() == [True] * 5
    assert sorted(map(tuple, archive.front.tolist())) == sorted(map(tuple, expected.tolist()))
    # fewer vectors than points: all of them
    archive = ParetoArchive(2, num_weights=4)
    archive_values(_batch(values), archive, ("agents", "state_value"), points=100)
    assert len(archive) == 24


def test_archive_values_respects_the_agent_mask_and_checks_it():
    values = torch.rand(3, 4, 2, generator=torch.Generator().manual_seed(0))
    values[:, 0] = 100.0  # agent 0 would dominate everything
    mask = torch.ones(3, 4, dtype=torch.bool)
    mask[:, 0] = False
    archive = ParetoArchive(2, num_weights=4)
    key = ("agents", "state_value")
    archive_values(_batch(values, mask), archive, key, agent_mask=("agents", "mask"))
    assert (archive.utopia < 100).all()
    archive_values(_batch(values), archive, key, agent_mask=("agents", "mask"))  # absent: all
    assert (archive.utopia == 100).all()
    with pytest.raises(ValueError, match=r"\('agents', 'mask'\) must be bool"):
        archive_values(_batch(values, mask.float()), archive, key, agent_mask=("agents", "mask"))
    bad = TensorDict({"agents": TensorDict({"state_value": values, "mask": mask[:, :2]}, [3])}, [3])
    with pytest.raises(ValueError, match=r"\('agents', 'mask'\) must have shape \[3, 4\]"):
        archive_values(bad, archive, key, agent_mask=("agents", "mask"))
    with pytest.raises(ValueError, match=r"missing key \('agents', 'value_target'\)"):
        archive_values(_batch(values), archive, ("agents", "value_target"))
    with pytest.raises(ValueError, match="points must be >= 1"):
        archive_values(_batch(values), archive, key, points=0)


class _Owner(nn.Module):
    def __init__(self, shared: nn.Module) -> None:
        super().__init__()
        self.net = nn.Linear(2, 2)
        self.shared = shared
        keep_out_of_state_dict(self, "shared")


def test_keep_out_of_state_dict_saves_without_and_loads_around_the_submodule():
    shared = nn.Linear(2, 1)
    owner = _Owner(shared)
    state = owner.state_dict()
    assert sorted(state) == ["net.bias", "net.weight"]
    assert "shared" not in state._metadata
    # nested in another module
    outer = nn.ModuleDict({"a": owner, "b": nn.Linear(1, 1)})
    assert sorted(outer.state_dict()) == ["a.net.bias", "a.net.weight", "b.bias", "b.weight"]
    # loading: strict, the submodule untouched, older state dicts with it accepted
    other = _Owner(nn.Linear(2, 1))
    before = other.shared.weight.detach().clone()
    legacy = {**state, "shared.weight": torch.full((1, 2), 7.0), "shared.bias": torch.ones(1)}
    for source in (state, legacy):
        other.load_state_dict(source)
        assert torch.equal(other.net.weight, owner.net.weight)
        assert torch.equal(other.shared.weight, before)
    outer2 = nn.ModuleDict({"a": _Owner(nn.Linear(2, 1)), "b": nn.Linear(1, 1)})
    outer2.load_state_dict(outer.state_dict())
    # the submodule still moves with the owner
    owner.to(torch.float64)
    assert shared.weight.dtype == torch.float64
    with pytest.raises(ValueError, match="has no submodule 'missing'"):
        keep_out_of_state_dict(owner, "missing")
