"""``cimorl-eval`` on checkpoints of tiny in-process training runs (cimorl and momappo)."""

from __future__ import annotations

import json
import logging
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _common import TINY_RUNS, tiered

from cimorl.apps.evaluate import main
from cimorl.errors import ConfigError
from cimorl.training import FILES, evaluate_checkpoint

RUNS = {k: TINY_RUNS[k] for k in ("cimorl", "momappo", "momix")}  # both scenarios, K = 4 and 2
EVAL = {"cimorl": {}, "momappo": {"eval_weights": 3, "eval_seed": 7}, "momix": {}}
#: the figures of each run (momix: plots=False, metrics.json alone; momappo draws attack-defend's)
PLOTS = {"cimorl": True, "momappo": True, "momix": False}
METRICS = ("hypervolume", "expected_utility", "sparsity", "spacing", "diversity")


@pytest.fixture(scope="module")
def checkpoints(tiny_checkpoints) -> dict[str, Path]:
    """cimorl (resource), momappo and momix (attack-defend, 2 x 2): conftest's shared runs."""
    return tiny_checkpoints


def finite(values) -> bool:
    return bool(np.isfinite(np.asarray(values, dtype=np.float64)).all())


@pytest.mark.parametrize("algo", tiered(list(RUNS), ["cimorl", "momix"]))
def test_evaluate_checkpoint_writes_metrics_and_plots(algo, checkpoints, tmp_path):
    result = evaluate_checkpoint(checkpoints[algo], tmp_path, plots=PLOTS[algo], **EVAL[algo])
    if PLOTS[algo]:
        for name in FILES.values():
            assert (tmp_path / name).stat().st_size > 0, name
    else:  # metrics.json alone, every figure None
        assert sorted(p.name for p in tmp_path.iterdir()) == [FILES["metrics"]]
        figures = {k: v for k, v in result["files"].items() if k != "metrics"}
        assert set(figures) == set(FILES) - {"metrics"} and set(figures.values()) == {None}
    assert json.loads((tmp_path / FILES["metrics"]).read_text()) == result
    k, w = len(result["objectives"]), EVAL[algo].get("eval_weights", 4)
    assert k == (4 if algo == "cimorl" else 2)
    assert np.asarray(result["returns"]).shape == (w, k) and finite(result["returns"])
    assert np.asarray(result["weights"]).shape == (w, k)
    assert result["eval_seed"] == EVAL[algo].get("eval_seed", 12345) and result["algo"] == algo
    bounds = result["bounds"]
    assert all(len(bounds[key]) == k for key in ("low", "high", "low_discounted"))
    assert all(h > lo for h, lo in zip(bounds["high"], bounds["low"], strict=True))
    for part, units in (("rollouts", "undiscounted"), ("critic", "discounted")):
        m = result[part]
        assert all(math.isfinite(m[key]) for key in METRICS), part
        assert len(m["ref_point"]) == k and m["units"].startswith(units)
        low, high = m["normalisation"]["low"], m["normalisation"]["high"]
        key = "low" if units == "undiscounted" else "low_discounted"
        assert low == bounds[key] and len(high) == k  # the run's own bounds
        assert all(len(p) == k for p in m["front"])  # all K objectives
    norm = np.asarray(result["normalised_returns"])
    expected = (np.asarray(result["returns"]) - bounds["low"]) / (
        np.asarray(bounds["high"]) - bounds["low"]
    )
    np.testing.assert_allclose(norm, expected, rtol=1e-10)
    episode = result["episode"]
    assert episode["steps"] == 10 and finite(episode["team_return"])
    source = "concentration" if algo == "cimorl" else "fixed weights"
    assert episode["weights_source"].startswith(source)
    if not EVAL[algo]:  # the final evaluation's weights, starts, bounds and reference point
        run = json.loads((checkpoints[algo].parent / "metrics.json").read_text())
        final = run["final_evaluations"]["final"]
        assert result["eval_episodes"] == run["summary"]["final_eval_episodes"]
        assert result["returns"] == final["returns"]
        assert result["rollouts"] == final["metrics"]
        assert result["bounds"] == run["summary"]["bounds"]


def test_the_reference_point_is_in_normalised_units_and_recorded(checkpoints, tmp_path):
    low = evaluate_checkpoint(
        checkpoints["momappo"], tmp_path / "a", ref_point=[-0.5] * 2, plots=False
    )
    high = evaluate_checkpoint(checkpoints["momappo"], tmp_path / "b", plots=False)
    for part in ("rollouts", "critic"):
        assert low[part]["ref_point"] == [-0.5, -0.5] and high[part]["ref_point"] == [0.0, 0.0]
        # a lower reference point (half the random policy's gap) adds volume
        assert low[part]["hypervolume"] > high[part]["hypervolume"]
        assert math.isfinite(low[part]["hypervolume"])


@pytest.mark.integration
def test_sampled_actions_are_recorded_and_reproducible(checkpoints, tmp_path):
    mean = evaluate_checkpoint(checkpoints["cimorl"], tmp_path / "m")
    sampled = evaluate_checkpoint(checkpoints["cimorl"], tmp_path / "s", eval_actions="sample")
    again = evaluate_checkpoint(checkpoints["cimorl"], tmp_path / "t", eval_actions="sample")
    assert (mean["eval_actions"], sampled["eval_actions"]) == ("mean", "sample")
    np.testing.assert_array_equal(sampled["returns"], again["returns"])
    assert not np.allclose(sampled["returns"], mean["returns"])


def test_missing_or_foreign_checkpoints_stop_with_one_clear_error(tmp_path, monkeypatch, caplog):
    with pytest.raises(ConfigError, match="does not exist"):
        evaluate_checkpoint(tmp_path / "nope.pt", tmp_path / "out")
    text = tmp_path / "notes.txt"
    text.write_text("not a checkpoint")
    with pytest.raises(ConfigError, match="not a cimorl-train checkpoint"):
        evaluate_checkpoint(text, tmp_path / "out")
    foreign = tmp_path / "model.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ConfigError, match="not a cimorl-train checkpoint"):
        evaluate_checkpoint(foreign, tmp_path / "out")
    # the console form logs it and exits with code 2 (Hydra's logging setup left out in-process)
    argv = [f"checkpoint={tmp_path / 'nope.pt'}", f"out={tmp_path / 'o'}"]
    quiet = ["hydra/job_logging=none", "hydra/hydra_logging=none"]
    monkeypatch.setattr(sys, "argv", ["cimorl-eval", *argv, *quiet])
    with (
        caplog.at_level(logging.ERROR, logger="cimorl.apps.evaluate"),
        pytest.raises(SystemExit) as e,
    ):
        main()
    assert e.value.code == 2
    assert "nope.pt' does not exist" in caplog.text


def test_the_headline_names_degenerate_fronts_and_empty_volumes():
    from cimorl.apps.evaluate import headline

    one = headline({"hypervolume": 0.2, "expected_utility": 0.1, "cardinality": 1})
    assert one.startswith("hypervolume 0.2,") and "degenerate front" in one
    none = headline({"hypervolume": 0.0, "expected_utility": -0.3, "cardinality": 7})
    assert "no point beats the reference point" in none and "7 non-dominated points" in none


@pytest.mark.integration
def test_console_form_runs_as_a_module(checkpoints, tmp_path):
    out = tmp_path / "eval"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "cimorl.apps.evaluate",
            f"checkpoint={checkpoints['momappo']}",
            f"out={out}",
            "eval_weights=2",
            "seed=3",
            "team_sizes=[2,3]",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert "cimorl-eval momappo on attack_defend" in done.stdout
    assert "hypervolume" in done.stdout
    for name in FILES.values():
        assert (out / name).stat().st_size > 0, name
    result = json.loads((out / FILES["metrics"]).read_text())
    assert len(result["returns"]) == 2 and result["eval_seed"] == 3
    assert "team sizes (trained at 2)" in done.stdout and "3 per team" in done.stdout
    assert json.loads((out / "team_sizes.json").read_text())["sizes"] == [2, 3]


def test_cimorl_match_writes_the_table(checkpoints, tmp_path, monkeypatch, capsys):
    from cimorl.apps.match import main as match_main

    paths = f"[{checkpoints['momappo']},{checkpoints['momix']}]"
    quiet = ["hydra/job_logging=none", "hydra/hydra_logging=none"]
    argv = [f"checkpoints={paths}", f"out={tmp_path / 'm'}", "episodes=1", "max_steps=5"]
    monkeypatch.setattr(sys, "argv", ["cimorl-match", *argv, *quiet])
    match_main()
    assert "| match | team | policy |" in capsys.readouterr().out
    assert (tmp_path / "m" / "matches.md").exists() and (tmp_path / "m" / "match_1.png").exists()


def test_a_tournament_rotates_the_checkpoints_over_the_teams(checkpoints, tmp_path):
    from cimorl.training import run_tournament

    paths = [checkpoints["momappo"], checkpoints["momix"]]
    rows = run_tournament(paths, tmp_path, episodes=2, seed=1, max_steps=8)
    assert [(r["match"], r["team"]) for r in rows] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    for team in (0, 1):  # every policy plays every team once
        assert {r["policy"].split()[0] for r in rows if r["team"] == team} == {"momappo", "momix"}
    assert {"attack +1", "defence", "total", "wins", "destroyed", "collisions"} <= set(rows[0])
    for name in ("matches.csv", "matches.md", "matches.json", "match_0.png", "match_1.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert json.loads((tmp_path / "matches.json").read_text())["rows"] == rows
    with pytest.raises(ConfigError, match="same scenario"):
        run_tournament([checkpoints["cimorl"], checkpoints["momappo"]], tmp_path / "x")
    with pytest.raises(ConfigError, match="at least two"):
        run_tournament([checkpoints["momappo"]], tmp_path / "y")
    with pytest.raises(ConfigError, match="one checkpoint per team"):
        run_tournament([checkpoints["momappo"]] * 3, tmp_path / "z")


@pytest.mark.parametrize(
    ("algo", "sizes"), [("cimorl", [3, 6]), ("momappo", [2, 4]), ("momix", [2, 3])]
)
def test_a_policy_runs_with_other_team_sizes(algo, sizes, checkpoints, tmp_path):
    from cimorl.training import evaluate_team_sizes

    report = evaluate_team_sizes(checkpoints[algo], sizes, tmp_path, eval_weights=2, episodes=1)
    k = 4 if algo == "cimorl" else 2
    assert report["sizes"] == sizes and report["trained_size"] == sizes[0]
    assert np.asarray(report["normalised_returns"]).shape == (2, k)
    assert finite(report["normalised_returns"])
    assert all(0.0 <= c <= 1.0 for c in report["disconnection"])
    for name in ("team_sizes.json", "team_sizes.csv", "team_sizes.md", "team_sizes.png"):
        assert (tmp_path / name).stat().st_size > 0, name


def test_a_team_size_the_policy_cannot_take_is_named(checkpoints, tmp_path):
    from cimorl.training import evaluate_team_sizes

    with pytest.raises(ConfigError, match="team size 1: the policy cannot act with it"):
        evaluate_team_sizes(checkpoints["cimorl"], [1], tmp_path)


#: the resource scenario at its smallest that still has a scripted controller to measure
SMALL_RESOURCE = {
    "name": "resource",
    "_target_": "cimorl.envs:ResourceAssignmentEnv",
    "max_steps": 12,
    "options": {"n_agents": 3, "n_consumers": 2},
}


def test_the_scripted_controller_is_evaluated_without_a_checkpoint(tmp_path):
    from cimorl.training import evaluate_scripted

    r = evaluate_scripted(SMALL_RESOURCE, tmp_path, eval_weights=3, episodes=2, seed=5)
    assert json.loads((tmp_path / FILES["metrics"]).read_text()) == r
    assert (r["policy"], r["controller"], r["eval_episodes"]) == (
        "scripted",
        "ResourceHeuristic",
        2,
    )
    for name in ("metrics", "front", "normalised_returns", "trajectories"):
        assert (tmp_path / FILES[name]).stat().st_size > 0, name
    assert r["files"]["critic_front"] is None and r["files"]["weights"] is None
    norm = np.asarray(r["normalised_returns"])  # [W, K]
    assert norm.shape == (3, 4)
    # it ignores the weights: one point, said so; the bounds were measured on its very starts,
    # so its returns are exactly the scripted level of those bounds
    np.testing.assert_allclose(norm, np.tile(norm[0], (3, 1)))
    np.testing.assert_allclose(norm[0], r["bounds"]["scripted_normalised"], rtol=1e-9)
    assert r["rollouts"]["cardinality"] == 1 and "ignores the objective weights" in r["note"]
    assert r["rollouts"]["expected_utility"] == pytest.approx(
        r["rollouts"]["expected_utility_conditioned"]
    )
    other = evaluate_scripted(
        SMALL_RESOURCE, tmp_path / "b", eval_weights=3, episodes=3, seed=5, plots=False
    )
    assert other["bounds"]["low"] != r["bounds"]["low"]  # other starts, other random level


def test_a_weight_aware_script_is_evaluated_as_a_front(tmp_path):
    from cimorl.training import evaluate_scripted

    env = {**SMALL_RESOURCE, "max_steps": 30}  # long enough for the choice of consumer to show
    kw = dict(eval_weights=4, episodes=2, seed=5, plots=False)
    ref = evaluate_scripted(env, tmp_path / "ref", **kw)
    same = evaluate_scripted(env, tmp_path / "p0", script={"preference": 0.0}, **kw)
    aware = evaluate_scripted(env, tmp_path / "p4", script={"preference": 4.0}, **kw)
    np.testing.assert_allclose(same["normalised_returns"], ref["normalised_returns"])
    assert ref["script"] == {} and aware["script"] == {"preference": 4.0}
    assert "reads the objective weights" in aware["note"] and "ignores" in ref["note"]
    norm, base = np.asarray(aware["normalised_returns"]), np.asarray(ref["normalised_returns"])
    assert not np.allclose(norm, np.tile(norm[0], (len(norm), 1)))  # a front, not a point
    # the weight that favours consumer 0 most over consumer 1 gets at least the reference's
    # delivery there; the bounds' scripted level stays the reference controller's
    w = np.asarray(aware["weights"])
    favour = int(np.argmax(w[:, 0] / w[:, 1]))
    assert norm[favour, 0] >= base[favour, 0] - 1e-9
    assert aware["bounds"]["scripted_normalised"] == ref["bounds"]["scripted_normalised"]
    with pytest.raises(ConfigError, match=r"\['bogus'\] are not arguments of ResourceHeuristic"):
        evaluate_scripted(env, tmp_path / "x", script={"bogus": 1}, **kw)
    with pytest.raises(ConfigError, match="preference must be a finite number"):
        evaluate_scripted(env, tmp_path / "x", script={"preference": float("nan")}, **kw)


def test_cimorl_eval_policy_scripted_takes_the_env_group(tmp_path, monkeypatch, capsys, caplog):
    quiet = ["hydra/job_logging=none", "hydra/hydra_logging=none"]
    argv = [
        "policy=scripted",
        *("env=attack_defend", "env.options.n_teams=2", "env.options.n_agents=2"),
        *("env.max_steps=8", "eval_weights=2", "episodes=2", f"out={tmp_path / 'ad'}"),
        "plots=false",  # the console option reaches evaluate_scripted
        "script={rush: 0.25}",  # and so do the controller's own arguments
    ]
    monkeypatch.setattr(sys, "argv", ["cimorl-eval", *argv, *quiet])
    main()
    text = capsys.readouterr().out
    assert "scripted controller (AttackDefendHeuristic, rush=0.25) on attack_defend" in text
    assert "2 weights x 2 starts" in text and "front is one point" in text
    result = json.loads((tmp_path / "ad" / FILES["metrics"]).read_text())
    assert np.asarray(result["returns"]).shape == (2, 2) and result["episode"]["steps"] == 8
    assert not list((tmp_path / "ad").glob("*.png"))
    assert {v for k, v in result["files"].items() if k != "metrics"} == {None}
    # a scenario without a scripted controller, a checkpoint run given an env: one clear error
    for args, message in (
        (["policy=scripted", "env=pettingzoo", "env.max_steps=4"], "has no scripted controller"),
        (["policy=scripted", "script=3"], "script must be a mapping"),
        (["checkpoint=x.pt", "script={preference: 1}"], "is for policy=scripted"),
        (["env=attack_defend", "checkpoint=x.pt"], "is for policy=scripted"),
        (["policy=scripted", "env_options={keep_range: 0.9}"], "env_options= is for a checkpoint"),
        (["checkpoint=x.pt", "env_options=3"], "env_options must be a mapping"),
        ([], "checkpoint is required"),
    ):
        caplog.clear()
        monkeypatch.setattr(sys, "argv", ["cimorl-eval", *args, f"out={tmp_path / 'x'}", *quiet])
        with (
            caplog.at_level(logging.ERROR, logger="cimorl.apps.evaluate"),
            pytest.raises(SystemExit) as e,
        ):
            main()
        assert e.value.code == 2 and message in caplog.text, args


def test_other_starts_of_a_checkpoint_get_bounds_measured_on_them(checkpoints, tmp_path):
    run = evaluate_checkpoint(checkpoints["momappo"], tmp_path / "a", plots=False)
    other = evaluate_checkpoint(
        checkpoints["momappo"], tmp_path / "b", eval_episodes=3, plots=False
    )
    assert run["bounds_source"].startswith("the run's") and run["eval_episodes"] == 2
    assert other["bounds_source"].startswith("measured") and other["eval_episodes"] == 3
    assert other["bounds"]["low"] != run["bounds"]["low"]


def test_env_options_evaluate_a_checkpoint_with_the_link_guard(checkpoints, tmp_path):
    """env_options={keep_range: d}: the guard flies the policy, the levels are measured anew."""
    run = evaluate_checkpoint(checkpoints["cimorl"], tmp_path / "a", plots=False)
    guarded = evaluate_checkpoint(
        checkpoints["cimorl"], tmp_path / "b", plots=False, env_options={"keep_range": 0.2}
    )
    assert run["env_options"] == {} and guarded["env_options"] == {"keep_range": 0.2}
    assert guarded["bounds_source"].startswith("measured")
    assert not np.allclose(guarded["returns"], run["returns"])  # the guard bent some actions
    saved = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert saved["env_options"] == {"keep_range": 0.2}
    with pytest.raises(ConfigError, match=r"env_options=\{'keep_range': 5\.0\}: .*keep_range"):
        evaluate_checkpoint(
            checkpoints["cimorl"], tmp_path / "c", plots=False, env_options={"keep_range": 5.0}
        )
