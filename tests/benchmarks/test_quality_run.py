"""The quality study reads the final evaluation, checks its targets on both sides and resumes.

The table and target tests run on synthetic ``metrics.json`` files written here (a run's layout,
numbers chosen to sit on either side of each threshold); the study's jobs are counted through a
monkeypatched ``train_run``. The slow test trains the CPU preset and asserts the targets.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from _common import TINY

import cimorl

PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "quality_run.py"
NAMES = ["consumer 1", "consumer 2", "consumer 3", "consumer 4", "collision", "connectivity"]
K = len(NAMES)
#: weight w favours objective w: the argmax of column k is row k
WEIGHTS = (0.5 * np.eye(K) + 0.5 / K).tolist()
SCRIPTED = [0.2, 0.24, 0.3, 0.23, 1.0, 1.0]
#: a run that meets every target: each number over its threshold by a margin
GOOD = {
    "favoured": [0.3, 0.3, 0.4, 0.3, 1.0, 1.0],
    "collision_min": 0.95,
    "connectivity_min": 0.95,
    "eu": 0.05,
    "euc": 0.04,
    "hv": 5e-3,
    "critic_points": 6,
    "scripted_eu": 0.035,
    "scripted_hv": 1.3e-3,
    "seed": 0,
    "minutes": 12.0,
}


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("benchmark_quality_run_study", PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def write_run(run: Path, **changes) -> Path:
    """A finished run's files with the numbers of ``GOOD`` updated by ``changes``."""
    v = {**GOOD, **changes}
    returns = np.tile([0.05, 0.05, 0.05, 0.05, 1.0, 1.0], (K, 1))  # [W, K]
    returns[np.arange(K), np.arange(K)] = v["favoured"]
    returns[0, 4], returns[1, 5] = v["collision_min"], v["connectivity_min"]
    low, high = np.zeros(K), np.r_[np.full(4, 10.0), 0.0, 0.0]
    low[4], low[5] = -3.0, -1.0
    span = high - low
    bounds = {
        "low": low.tolist(),
        "high": high.tolist(),
        "low_discounted": low.tolist(),
        "high_discounted": high.tolist(),
        "gamma": 0.99,
        "sources": ["analytic"] * 5 + ["analytic, reached at random: low = high - 1"],
        "scripted_normalised": SCRIPTED,
    }
    critic = [(low + span * (0.1 + 0.8 * i / 8)).tolist() for i in range(v["critic_points"])]
    metrics = {"rho": 0.01, "expected_utility": v["eu"], "hypervolume": v["hv"]}
    metrics["expected_utility_conditioned"] = v["euc"]
    start = np.zeros((K, K))
    final = {"frames": 1000, "episodes": 16, "normalised_returns": returns.tolist()}
    ends = {
        "initial": {
            "frames": 0,
            "episodes": 16,
            "normalised_returns": start.tolist(),
            "metrics": {**metrics, "expected_utility": -0.7, "hypervolume": 0.0},
            "critic_front": critic[:1],
        },
        "final": {**final, "metrics": metrics, "critic_front": critic},
    }
    favoured = returns[np.asarray(WEIGHTS).argmax(0), np.arange(K)]
    summary = {
        "seed": v["seed"],
        "frames": 1000,
        "final_eval_episodes": 16,
        "objectives": NAMES,
        "weights": WEIGHTS,
        "ref_point": [0.0] * K,
        "bounds": bounds,
        "initial": {"expected_utility": -0.7, "expected_utility_conditioned": -0.7},
        "final": {
            "expected_utility": v["eu"],
            "expected_utility_conditioned": v["euc"],
            "hypervolume": v["hv"],
        },
        "vs_scripted": {
            "scripted_normalised": SCRIPTED,
            "at_favouring_weight": favoured.tolist(),
            "objectives_above": int((favoured > np.asarray(SCRIPTED)).sum()),
            "scripted_expected_utility": v["scripted_eu"],
            "scripted_hypervolume": v["scripted_hv"],
        },
    }
    summary["initial"]["hypervolume"] = 0.0
    # the curves: two evaluations on the training starts, the last ending where the final does
    evaluations = [
        {"frames": 0, "normalised_returns": start.tolist()},
        {"frames": 1000, "normalised_returns": returns.tolist()},
    ]
    run.mkdir(parents=True, exist_ok=True)
    (run / "metrics.json").write_text(
        json.dumps({"summary": summary, "final_evaluations": ends, "evaluations": evaluations})
    )
    (run / "bounds.json").write_text(json.dumps({"scripted_normalised": SCRIPTED}))
    (run / "metrics.csv").write_text(f"frames,time_s\n1000,{60 * v['minutes']}\n")
    return run


def test_a_run_that_meets_every_target_holds_all(study, tmp_path):
    summary = study.run_summary(write_run(tmp_path / "run"))
    checks = study.targets(summary)
    assert len(checks) == 10  # 4 deliveries, collision, connectivity, 2 EUs, HV, critic front
    assert all(held for held, _, _ in checks.values()), checks
    assert summary["scripted"]["at_favouring_weight"] == SCRIPTED
    assert summary["random"]["at_favouring_weight"] == [0, 0, 0, 0, 0, 1]  # connectivity: flat
    assert summary["critic_front_points"] == 6 and summary["minutes"] == 12.0


D = GOOD["favoured"]
#: (target, numbers just below its threshold, just at or above it)
FLIPS = [
    (
        "consumer 2 at its weight >= scripted",
        {"favoured": [D[0], 0.23, *D[2:]]},
        {"favoured": [D[0], 0.24, *D[2:]]},
    ),
    (
        "collision >= scripted - 0.1 at every weight",
        {"collision_min": 0.895},
        {"collision_min": 0.905},
    ),
    ("connectivity >= 0.9 at every weight", {"connectivity_min": 0.89}, {"connectivity_min": 0.9}),
    ("EU over the front > scripted", {"eu": 0.035}, {"eu": 0.036}),
    ("EU of the conditioned policy > scripted", {"euc": 0.034}, {"euc": 0.036}),
    ("HV > 0 and >= 2x the scripted point's", {"hv": 2.5e-3}, {"hv": 2.7e-3}),
    (
        "HV > 0 and >= 2x the scripted point's",
        {"hv": 0.0, "scripted_hv": 0.0},
        {"hv": 1e-9, "scripted_hv": 0.0},
    ),
    ("critic front >= 5 points", {"critic_points": 4}, {"critic_points": 5}),
]


@pytest.mark.parametrize(("target", "below", "above"), FLIPS)
def test_each_target_flips_where_its_number_crosses_the_threshold(
    study, tmp_path, target, below, above
):
    missed = study.targets(study.run_summary(write_run(tmp_path / "below", **below)))
    held = study.targets(study.run_summary(write_run(tmp_path / "above", **above)))
    assert missed[target][0] is False and held[target][0] is True
    # the others stay held: each target reads its own number
    assert [n for n, (h, _, _) in missed.items() if not h] == [target]
    assert all(h for h, _, _ in held.values())
    _, got, wanted = missed[target]
    assert got <= wanted  # missed by (got - wanted), printed with its sign
    line = next(x for x in study.format_targets(missed).splitlines() if target in x)
    assert line.startswith("  [missed]") and line.endswith(f", {got - wanted:+.3g})")


def test_the_table_gives_mean_and_t_interval_over_seeds_and_the_reference_rows(
    study, tmp_path, capsys
):
    out = tmp_path / "study"
    write_run(out / "a" / "seed0", favoured=[0.1, *D[1:]], seed=0)
    write_run(out / "a" / "seed1", favoured=[0.3, *D[1:]], seed=1)
    write_run(out / "b" / "seed0", favoured=[0.25, *D[1:]], hv=1e-3, seed=0)
    result = study.main(["--read", str(out)])  # no study.json: configs and seeds from the folders
    rows = {
        line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
        for line in (out / "study.md").read_text().splitlines()
        if line.startswith("| ") and not line.startswith("| config")
    }
    # two seeds, 0.1 and 0.3: mean 0.2, t(0.975, 1) = 12.706 x std 0.1414 / sqrt 2 = 1.27
    assert rows["a"][:3] == ["2", "1000", "0.2 ± 1.3"]
    assert rows["b"][:3] == ["1", "1000", "0.25"]  # one seed: the value alone
    assert rows["*scripted*"][2:8] == ["0.2", "0.24", "0.3", "0.23", "1", "1"]
    assert rows["*random*"][2:8] == ["0", "0", "0", "0", "0", "1"]
    assert rows["a"][-1] == "12 ± 0" and rows["*scripted*"][-3:-1] == ["—", "—"]
    assert (out / "curves.png").stat().st_size > 0
    assert capsys.readouterr().out.count("| a | 2 | 1000 |") == 1
    # the targets of the means: a holds consumer 1 (0.2 >= 0.2), b misses the HV (1e-3 < 2.6e-3)
    assert result["configs"]["a"]["targets"]["consumer 1 at its weight >= scripted"][0] is True
    hv = result["configs"]["b"]["targets"]["HV > 0 and >= 2x the scripted point's"]
    assert hv == (False, 1e-3, pytest.approx(2.6e-3))
    mean, half = study.interval([0.1, 0.3])
    assert mean == pytest.approx(0.2) and half == pytest.approx(12.7062 * 0.1, rel=1e-4)


def test_a_run_without_its_final_evaluation_is_refused_with_what_is_missing(study, tmp_path):
    run = write_run(tmp_path / "run")
    metrics = json.loads((run / "metrics.json").read_text())
    metrics["final_evaluations"] = {}  # a run written before final_eval_episodes
    (run / "metrics.json").write_text(json.dumps(metrics))
    assert not study.finished(run)
    with pytest.raises(ValueError, match="has no final_evaluations"):
        study.run_summary(run)


def test_study_configs_from_the_command_line_and_from_a_file(study, tmp_path):
    spec = study.parse_study(
        [["tp=+preset=throughput", "algo=momappo"], ["base"], ["q=algo.rho=0.1 seed=3"]]
    )
    assert spec == {
        "tp": ["+preset=throughput", "algo=momappo"],
        "base": [],
        "q": ["algo.rho=0.1", "seed=3"],
    }
    (tmp_path / "s.yaml").write_text("a: [+preset=cpu60]\nb: algo=momappo seed=1\nc:\n")
    assert study.parse_study([[str(tmp_path / "s.yaml")]]) == {
        "a": ["+preset=cpu60"],
        "b": ["algo=momappo", "seed=1"],
        "c": [],
    }
    (tmp_path / "s.json").write_text(json.dumps({"x": ["algo=momappo"]}))
    assert study.parse_study([[str(tmp_path / "s.json")]]) == {"x": ["algo=momappo"]}
    with pytest.raises(ValueError, match="names the config 'a' twice"):
        study.parse_study([["a"], ["a=seed=1"]])
    with pytest.raises(ValueError, match="names a directory"):
        study.parse_study([["../up=seed=1"]])
    # two configs after one --study (nargs): refused, not read as overrides of the first
    with pytest.raises(ValueError, match=r"'b=\+preset=cpu60' names another config"):
        study.parse_study([["a=algo=momix", "b=+preset=cpu60", "algo=momappo"]])
    (tmp_path / "bad.yaml").write_text("a: {seed: 1}\n")
    with pytest.raises(ValueError, match="config 'a' must list its overrides"):
        study.parse_study([[str(tmp_path / "bad.yaml")]])
    # a config's override replaces the common one of its key; the seed comes last
    jobs = study.study_jobs(tmp_path, spec, [2], ["algo=cimorl", "+preset=paper"])
    assert jobs[0].overrides == ("+preset=throughput", "algo=momappo", "seed=2")
    assert jobs[0].out == tmp_path / "tp" / "seed2"
    assert jobs[2].overrides == ("algo=cimorl", "+preset=paper", "algo.rho=0.1", "seed=2")


def test_finished_jobs_are_skipped_and_killed_ones_resume_or_restart(study, tmp_path, monkeypatch):
    calls = []

    def fake_train(out: Path, overrides: list[str]) -> None:
        calls.append((out, overrides))
        seed = int(next(o for o in overrides if o.startswith("seed=")).split("=")[1])
        write_run(out, seed=seed)

    monkeypatch.setattr(study, "train_run", fake_train)
    monkeypatch.setattr(study, "plot_curves", lambda out, runs, names: out)  # drawn elsewhere
    out = tmp_path / "study"
    argv = ["--out", str(out), "--study", "a=algo.policy_signal=j_max", "--study", "b"]
    argv += ["--seeds", "0", "1", "--frames", "1000"]
    result = study.main(argv)
    assert len(calls) == 4 and set(result["jobs"].values()) == {"trained"}
    a1 = out / "a" / "seed1"
    overrides = dict(calls)[a1]
    assert {"algo.policy_signal=j_max", "seed=1", "experiment.total_frames=1000"} <= set(overrides)
    assert "experiment.overwrite=true" in overrides
    # everything finished: nothing trains again
    calls.clear()
    result = study.main(argv)
    assert calls == [] and set(result["jobs"].values()) == {"skipped"}
    assert result["configs"]["a"]["runs"] == 2
    # a job killed after a checkpoint resumes from it; one killed before any restarts
    (a1 / "metrics.json").unlink()
    (a1 / "checkpoint.pt").write_bytes(b"")
    b0 = out / "b" / "seed0"
    metrics = json.loads((b0 / "metrics.json").read_text())
    (b0 / "metrics.json").write_text(json.dumps({**metrics, "final_evaluations": {}}))
    result = study.main(argv)
    assert [c[0] for c in calls] == [a1, b0]
    assert f"experiment.resume='{(a1 / 'checkpoint.pt').resolve()}'" in calls[0][1]
    assert "experiment.overwrite=true" in calls[1][1]
    assert result["jobs"]["a/seed1"] == "resumed" and result["jobs"]["b/seed0"] == "trained"
    # a config whose overrides changed is refused, not read as the old runs
    calls.clear()
    argv[3] = "a=algo.policy_signal=weighted_sum"
    result = study.main(argv)
    assert calls == [] and set(result["failed"]) == {"a/seed0", "a/seed1"}
    assert "delete the directory" in result["failed"]["a/seed0"]
    assert set(result["configs"]) == {"b"}  # a's runs are not read as the new a
    # another process's configs on the same OUT: the record keeps both for --read
    assert study.main(["--out", str(out), "--study", "c", "--seeds", "0"])["jobs"] == {
        "c/seed0": "trained"
    }
    recorded = json.loads((out / "study.json").read_text())["configs"]
    assert recorded == {"a": ["algo.policy_signal=j_max"], "b": [], "c": []}
    assert set(study.main(["--read", str(out)])["configs"]) == {"a", "b", "c"}


@pytest.mark.integration
def test_two_jobs_run_at_once_in_their_own_processes(study, tmp_path, capsys):
    """``--jobs 2``: each job a process of its own; their runs are read as the in-process ones."""
    out = tmp_path / "study"
    tiny = [*TINY[:5], "experiment.eval_weights=4", "experiment.final_eval_episodes=2"]
    argv = ["--out", str(out), "--study", "a", "--seeds", "0", "1", "--jobs", "2"]
    result = study.main([*argv, "--frames", "20", "--", *tiny, "experiment.plots=false"])
    assert result["failed"] == {} and result["jobs"] == {"a/seed0": "trained", "a/seed1": "trained"}
    assert result["configs"]["a"]["runs"] == 2
    assert (out / "a" / "seed0.log").exists() and "| a | 2 |" in capsys.readouterr().out


CPU60 = Path(cimorl.__file__).parent / "conf" / "preset" / "cpu60.yaml"


@pytest.mark.slow
@pytest.mark.timeout(4 * 3600)
def test_the_cpu_preset_meets_the_targets_on_seed_0(study, tmp_path):
    """``+preset=cpu60`` on seed 0 beats the scripted controller on every target."""
    if not CPU60.exists():
        pytest.skip(f"the CPU preset is not defined: no {CPU60}")
    result = study.main(["--out", str(tmp_path), "--study", "cpu60=+preset=cpu60", "--seeds", "0"])
    assert result["failed"] == {}
    checks = result["configs"]["cpu60"]["targets"]
    missed = {n: (got, want) for n, (held, got, want) in checks.items() if not held}
    assert not missed, f"targets missed (measured, wanted): {missed}"
