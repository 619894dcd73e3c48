"""The encoder benchmark measures both encoders of both scenarios; the lean one and deduplicated sets are the smaller."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import torch

PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "encoder_throughput.py"


def test_encoder_throughput_reports_both_encoders_per_scenario(capsys):
    spec = importlib.util.spec_from_file_location("benchmark_encoder_throughput", PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    threads = torch.get_num_threads()
    try:
        results = module.main(["--samples", "5", "6", "--repeats", "1", "--threads", "1"])
    finally:
        torch.set_num_threads(threads)
    assert set(results) == {"resource", "attack_defend"}
    for rows in results.values():
        # one call on 2B frames over two on B, per B: what a stacked actor + critic call bounds
        bound = rows.pop("stack_bound")
        assert set(bound) == {"fwd_bwd_5", "fwd_bwd_6"} and all(v > 0 for v in bound.values())
        assert set(rows) == {"deepsets", "lean", "entrywise"}
        for row in rows.values():
            assert set(row) == {"fwd_bwd_5", "fwd_bwd_6", "flops_fwd_bwd", "params", "act_1"}
            assert all(v > 0 for v in row.values())
        # counted, not timed: the lean encoder does fewer matrix FLOPs with fewer parameters
        assert rows["lean"]["flops_fwd_bwd"] < rows["deepsets"]["flops_fwd_bwd"] / 4
        assert rows["lean"]["params"] < rows["deepsets"]["params"] / 4
    # the resource sets' distinct values save FLOPs (5 envs: 300 entries, above the threshold);
    # the attacker-defender has no scalar sets
    resource, attack = results["resource"], results["attack_defend"]
    assert resource["deepsets"]["flops_fwd_bwd"] < 0.8 * resource["entrywise"]["flops_fwd_bwd"]
    assert attack["deepsets"]["flops_fwd_bwd"] == attack["entrywise"]["flops_fwd_bwd"]
    out = capsys.readouterr().out
    assert "deep/entry" in out and "one deepsets call on 12 frames / two on 6" in out
