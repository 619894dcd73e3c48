"""Every benchmark runs, on tiny sizes, so that none of them rots between measurements."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
from _common import TINY

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_every_benchmark_has_a_smoke_run_here():
    assert {p.stem for p in BENCHMARKS.glob("*.py")} == set(SMOKE)


SMOKE = {
    "env_throughput": ["--steps", "3", "--sizes", "1", "4", "--threads", "1"],
    "imitation_probe": ["--steps", "2", "--envs", "2", "--eval-envs", "2", "--max-steps", "5"],
    "encoder_throughput": ["--samples", "4", "--repeats", "1", "--threads", "1"],
    "weights_step": ["--agents", "5", "--envs", "4", "--quick", "--seeds", "1", "--steps", "5"],
    "experts_latency": ["--quick", "--threads", "1"],
    "mavlink_loop": ["--vehicles", "2", "--steps", "5", "--simulator", "thread", "--commands", "1"],
    "momix_throughput": ["--preset", "smoke", "--repeats", "1", "--threads", "1"],
    # {ckpt}: the shared tiny default run (test_expert_control_compares_policy_and_expert)
    "expert_control": [
        "--checkpoint",
        "{ckpt}",
        "--weights",
        "2",
        "--starts",
        "2",
        "--samples",
        "2",
        "--horizon",
        "1",
    ],
    # {ckpt}: the tiny guided run against scripted teams (test_guide_fit_splits_by_role)
    "guide_fit": ["--checkpoint", "{ckpt}", "--envs", "2", "--steps", "8"],
    # nargs="+" options first, then one-value options, then the overrides
    "expert_comparison": [
        "--algos",
        "cimorl_mppi",
        "cimorl_ts",
        "--seeds",
        "0",
        "--out",
        "{tmp}/cmp",
        "--frames",
        "40",
        *TINY[:6],
        *TINY[7:],
        "algo.expert.samples=2",
        "algo.expert.horizon=1",
    ],
    "train_throughput": ["--preset", "smoke", "--iterations", "1", "--profile"],
    # {ckpt}: the shared tiny default run (conftest's tiny_checkpoints); rows for 1 and 2 substeps
    "weight_exchange": [
        "--checkpoint",
        "{ckpt}",
        "--substeps",
        "2",
        "--quick",
        "--out",
        "{tmp}/run",
    ],
    # one pair of tiny runs, the final evaluation on its own starts (run beside the last one)
    "readme_job": [
        "--pairs",
        "1",
        "--out",
        "{tmp}/runs",
        *TINY,
        "experiment.final_eval_episodes=3",
    ],
    # {tmp}: the test's temporary folder; TINY's sizes, two evaluations, a final one on 16 starts
    "quality_run": [
        "--frames",
        "40",
        "--eval-every",
        "1",
        "--out",
        "{tmp}/run",
        "--sample",
        *TINY[:5],
    ],
}


@pytest.mark.parametrize(
    "name", sorted(set(SMOKE) - {"quality_run", "expert_control", "guide_fit"})
)
def test_benchmark_runs(name, capsys, tmp_path, tiny_checkpoints):
    import torch

    threads = torch.get_num_threads()
    uses_ckpt = any("{ckpt}" in a for a in SMOKE[name])
    ckpt = tiny_checkpoints["default"] if uses_ckpt else None  # trained once, on first use
    try:
        _load(name).main([a.format(tmp=tmp_path, ckpt=ckpt) for a in SMOKE[name]])
    finally:
        torch.set_num_threads(threads)  # a benchmark sets its own
    out = capsys.readouterr().out
    assert out.strip(), f"{name} printed nothing"


@pytest.mark.integration
def test_train_throughput_runs_with_the_async_collector(capsys):
    import torch

    threads = torch.get_num_threads()
    try:
        results = _load("train_throughput").main(
            ["--preset", "smoke", "--iterations", "1", "--threads", "1", "--collector", "async"]
        )
    finally:
        torch.set_num_threads(threads)
    assert "async collector" in capsys.readouterr().out
    assert results["cimorl"]["frames"] == 20 and results["cimorl"]["epochs"] > 0


@pytest.mark.integration
def test_quality_run_reads_every_criterion_from_the_run(tmp_path, capsys):
    """The checks follow the run's final evaluation: a doctored one that meets every criterion
    holds all (and the curves' evaluations, ``evaluations``, are not what they read)."""
    import json

    module = _load("quality_run")
    run = tmp_path / "run" / "default" / "seed0"  # a study of one config, "default", seed 0
    study = module.main([a.format(tmp=tmp_path) for a in SMOKE["quality_run"]])
    assert study["jobs"] == {"default/seed0": "trained"} and "| default | 1 |" in (
        capsys.readouterr().out
    )
    module.main(["--read", str(run), "--sample"])
    printed = capsys.readouterr().out
    assert "held:" in printed and "final checkpoint with sampled actions" in printed
    assert "targets held:" in printed
    metrics = json.loads((run / "metrics.json").read_text())
    k = len(metrics["summary"]["objectives"])
    weights = metrics["summary"]["weights"]
    ends = metrics["final_evaluations"]
    assert ends["final"]["episodes"] == 16  # the final evaluation, not the curves' 2 starts
    last = ends["final"]
    start = ends["initial"]["normalised_returns"]
    # every objective better than at the start, by a weight-dependent 0.3-wide spread
    last["normalised_returns"] = [
        [s + 0.5 + 0.3 * i / (len(weights) - 1) for s in row] for i, row in enumerate(start)
    ]
    low, high = (
        np.asarray(metrics["summary"]["bounds"][b]) for b in ("low_discounted", "high_discounted")
    )
    last["critic_front"] = [(low + (high - low) * i / 4).tolist() for i in range(5)]  # 5 points
    metrics["evaluations"][-1]["normalised_returns"] = start  # the curves' last: no gain there
    metrics["evaluations"][-1]["critic_front"] = [low.tolist()]
    (run / "metrics.json").write_text(json.dumps(metrics))
    rows = (run / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    balanced = [
        ",".join(
            str(1 / k) if h.startswith("j_max_hist_") else v
            for h, v in zip(header, r.split(","), strict=True)
        )
        for r in rows[1:]
    ]
    (run / "metrics.csv").write_text("\n".join([rows[0], *balanced]) + "\n")
    result = module.criteria(run)
    assert all(result["checks"].values()), result["checks"]
    # and each criterion can fail on its own: pin j_max on one objective
    pinned = [
        ",".join(
            ("1.0" if h == "j_max_hist_0" else "0.0") if h.startswith("j_max_hist_") else v
            for h, v in zip(header, r.split(","), strict=True)
        )
        for r in rows[1:]
    ]
    (run / "metrics.csv").write_text("\n".join([rows[0], *pinned]) + "\n")
    checks = module.criteria(run)["checks"]
    assert checks["no objective holds j_max > 60% after the first tenth"] is False
    assert sum(checks.values()) == len(checks) - 1
    # a method without a worst objective (MOMAPPO logs no j_max_hist): that check is n/a
    keep = [i for i, h in enumerate(header) if not h.startswith("j_max_hist_")]
    (run / "metrics.csv").write_text(
        "\n".join(",".join(r.split(",")[i] for i in keep) for r in rows) + "\n"
    )
    result = module.criteria(run)
    assert result["checks"]["no objective holds j_max > 60% after the first tenth"] is None
    assert result["held"] == len(checks) - 1
    assert "(not applicable)" in module.report(result)
    # and 5 critic points 1e-6 apart are one point
    last["critic_front"] = [(low + 1e-6 * i).tolist() for i in range(5)]
    (run / "metrics.json").write_text(json.dumps(metrics))
    assert module.criteria(run)["critic_front_points"] == 1


def test_expert_control_compares_policy_and_expert(tiny_checkpoints, capsys):
    args = [a.format(ckpt=tiny_checkpoints["default"]) for a in SMOKE["expert_control"]]
    out = _load("expert_control").main(args)
    assert set(out) == {"policy", "expert (mppi)", "scripted"}  # the script on the same starts
    assert len(out["policy"]["normalised_mean"]) == 6
    for row in out.values():  # the conditioned policy's EU is never above the front's
        assert row["expected_utility_conditioned"] <= row["expected_utility"] + 1e-12
    assert "expert minus policy" in capsys.readouterr().out


def test_guide_fit_splits_by_role(tiny_checkpoints, capsys):
    args = [a.format(ckpt=tiny_checkpoints["vs_scripted"]) for a in SMOKE["guide_fit"]]
    out = _load("guide_fit").main(args)
    assert out and {k.split("/")[0] for k in out} == {"team_0"}  # the learned team only
    assert sum(r["share"] for r in out.values()) == pytest.approx(1.0)  # of its alive steps
    for r in out.values():
        assert r["distance_median"] >= 0 and 0 <= r["angle_median_deg"] <= 180
    assert "| team_0 |" in capsys.readouterr().out
    # --states guide: the guide flies the team, so other states are visited than the policy's
    on_guide = _load("guide_fit").main([*args, "--states", "guide"])
    assert sum(r["share"] for r in on_guide.values()) == pytest.approx(1.0)
    assert on_guide != out and "on the guide's states" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="not guided by the attacker-defender script"):
        _load("guide_fit").main(["--checkpoint", str(tiny_checkpoints["default"])])
