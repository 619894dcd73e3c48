"""End-to-end runs of ``cimorl-train`` on tiny budgets, in-process through Hydra's compose API."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from _common import SMALL_TEAMS, TINY, make_cfg, tiered
from hydra import compose, initialize_config_module
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from cimorl.algorithms.config import ModelConfig
from cimorl.errors import ConfigError
from cimorl.training import (
    Experiment,
    compute_bounds,
    evaluate_checkpoint,
    make_env_factory,
    train,
)
from cimorl.training.background import fork_available

CONF = Path(__file__).resolve().parents[2] / "cimorl" / "conf"
#: every algorithm option (a new YAML in conf/algo is covered without editing this file)
ALGOS = sorted(p.stem for p in (CONF / "algo").glob("*.yaml"))


FIGURES = ("front.png", "learning_curves.png", "objectives.png", "critic_front.png")


def check_run(out: Path, summary: dict) -> None:
    for name in ("metrics.json", "metrics.csv", "checkpoint.pt"):
        assert (out / name).exists() and (out / name).stat().st_size > 0, name
    if yaml.safe_load((out / "config.yaml").read_text())["experiment"]["plots"]:
        for name in FIGURES:
            assert (out / name).stat().st_size > 0, name
    else:  # experiment.plots=false: metrics only
        assert not list(out.glob("*.png"))
    data = json.loads((out / "metrics.json").read_text())
    for part in ("initial", "final"):
        for key in ("hypervolume", "expected_utility"):
            assert math.isfinite(data["summary"][part][key])
    final_bounds = data["summary"]["bounds"]  # the metrics state their normalisation
    assert final_bounds == json.loads((out / "final_bounds.json").read_text())
    bounds = json.loads((out / "bounds.json").read_text())  # the curves' (their own starts)
    k = len(bounds["low"])
    assert all(h > lo for h, lo in zip(bounds["high"], bounds["low"], strict=True))
    last = data["evaluations"][-1]
    assert last["metrics"]["normalisation"] == {"low": bounds["low"], "high": bounds["high"]}
    final = data["final_evaluations"]["final"]
    assert final["metrics"]["normalisation"] == {
        "low": final_bounds["low"],
        "high": final_bounds["high"],
    }
    assert final["episodes"] == data["summary"]["final_eval_episodes"]
    assert len(last["returns"][0]) == len(last["normalised_returns"][0]) == k
    assert summary["frames"] == 40
    assert all(math.isfinite(v) for row in data["evaluations"] for r in row["returns"] for v in r)


#: what an algorithm needs on TINY's two iterations
NEEDS = {"momappo_multi": ["algo.num_policy_weights=2"]}  # one iteration per policy


#: one tiny run per algorithm family in the default tier (PPO, with an expert, off-policy, one
#: policy per weight); the other algorithms run in the integration tier
FAMILIES = ("cimorl", "cimorl_mppi", "momix", "momappo_multi")


@pytest.mark.parametrize("algo", tiered(ALGOS, FAMILIES))
def test_every_algo_runs_on_the_resource_scenario(algo, tmp_path, monkeypatch):
    plots = ["experiment.plots=true"] if algo == "cimorl" else []  # the figures, once
    import cimorl.plots

    drawn, plot_front = [], cimorl.plots.plot_front
    monkeypatch.setattr(
        cimorl.plots,
        "plot_front",
        lambda points, *a, **kw: drawn.append(points) or plot_front(points, *a, **kw),
    )
    summary = train(make_cfg(f"algo={algo}", *NEEDS.get(algo, []), *plots), tmp_path)
    check_run(tmp_path, summary)
    if plots:  # front.png carries the scripted controller's point beside the fronts
        rollouts = [d for d in drawn if isinstance(d, dict) and "scripted controller" in d]
        assert rollouts, [list(d) if isinstance(d, dict) else type(d) for d in drawn]
        level = json.loads((tmp_path / "metrics.json").read_text())["summary"]["vs_scripted"]
        np.testing.assert_allclose(
            rollouts[-1]["scripted controller"][0], level["scripted_normalised"]
        )


def test_the_readme_job_runs_guided_with_relative_actions(tmp_path):
    """``cimorl-train +preset=guided`` (the README's main job) at TINY's sizes: TINY's budget wins
    over the preset's, the script guides and imitation steps run, the actions are relative."""
    cfg = make_cfg("+preset=guided")
    assert cfg.experiment.total_frames == 40 and cfg.model.action_reference == "relative"
    summary = train(cfg, tmp_path)
    check_run(tmp_path, summary)
    assert summary["algo"] == "cimorl_guided"
    rows = json.loads((tmp_path / "metrics.json").read_text())["evaluations"]
    assert rows, "no evaluation row"
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    assert "loss_imitation" in header


@pytest.mark.parametrize(
    "algo", tiered(["cimorl", "momappo", "cimorl_mppi", "cimorl_ts"], ["cimorl"])
)
def test_attack_defend_runs_with_one_shared_policy(algo, tmp_path):
    cfg = make_cfg(
        "env=attack_defend", f"algo={algo}", "env.options.n_teams=2", "env.options.n_agents=2"
    )
    summary = train(cfg, tmp_path)
    check_run(tmp_path, summary)


@pytest.mark.parametrize("algo", ["cimorl", "momix"])
def test_encoder_options_train_and_come_back_with_the_checkpoint(algo, tmp_path):
    import torch

    from cimorl.training import load_policy

    cfg = make_cfg(
        "env=attack_defend",
        f"algo={algo}",
        *SMALL_TEAMS[1:],
        "model.encoder_options={intruders: true}",
    )
    check_run(tmp_path, train(cfg, tmp_path))
    algorithm = load_policy(tmp_path / "checkpoint.pt")
    modules = next(iter(algorithm.modules.values()))
    nets = [v for v in vars(modules).values() if isinstance(v, torch.nn.Module)]
    encoders = [m for net in nets for m in net.modules() if hasattr(m, "intruders")]
    assert encoders and all(e.intruders for e in encoders)  # rebuilt as trained
    with pytest.raises(ValueError, match="encoder_options must be a mapping"):
        ModelConfig(features=8, hidden=[8], normalisation="minmax", share_parameters=True,
                    conditioning="scale", encoder_options=[1])  # fmt: skip


def test_pettingzoo_path_trains_through_the_wrapper(tmp_path):
    cfg = make_cfg(
        "env=pettingzoo",
        "env.num_envs=1",
        "+env.options.kwargs.n_agents=3",
        "algo.frames_per_batch=10",
        "experiment.total_frames=20",
        "experiment.eval_weights=2",
    )
    summary = Experiment(cfg, tmp_path).run()
    assert summary["frames"] == 20
    assert (tmp_path / "metrics.json").exists()


def test_pettingzoo_env_without_vector_rewards_is_refused(tmp_path):
    cfg = make_cfg(
        "env=pettingzoo",
        "env.options.import_path=cimorl.testing:ChaseParallelEnv",
        "+env.options.kwargs.num_objectives=null",
    )
    with pytest.raises(ConfigError, match="no vector reward"):
        Experiment(cfg, tmp_path)


def test_unknown_keys_and_options_stop_before_training():
    with pytest.raises(ConfigCompositionException):
        make_cfg("algo.learning_rate=0.1")  # not a field of the schema
    with pytest.raises(ConfigCompositionException):
        make_cfg("algo=ppo")  # not an option of the group


def _rows(run: Path) -> list[dict[str, str]]:
    """metrics.csv of a run without its wall-clock column."""
    import csv

    with (run / "metrics.csv").open() as f:
        return [{k: v for k, v in row.items() if k != "time_s"} for row in csv.DictReader(f)]


@pytest.mark.integration
@pytest.mark.parametrize("algo", ["cimorl", "momix"])  # on-policy, and off-policy with a replay
def test_resume_gives_the_same_metrics_as_an_uninterrupted_run(algo, tmp_path):
    budget = [
        "experiment.total_frames=60",
        "experiment.eval_every=1",
        "experiment.final_eval_episodes=3",  # the initial policy's final-starts evaluation resumes
        f"algo={algo}",
    ]
    full = tmp_path / "full"
    train(make_cfg(*budget), full)
    part = tmp_path / "part"
    assert train(make_cfg(*budget, "experiment.stop_after=2"), part) == {"stopped_at": 2}
    resumed = tmp_path / "resumed"
    train(make_cfg(*budget, f"experiment.resume={part / 'checkpoint.pt'}"), resumed)
    a = json.loads((full / "metrics.json").read_text())
    b = json.loads((resumed / "metrics.json").read_text())
    assert [e["returns"] for e in a["evaluations"]] == [e["returns"] for e in b["evaluations"]]
    assert a["summary"]["final"] == b["summary"]["final"]
    assert a["final_evaluations"] == b["final_evaluations"]
    assert _rows(full) == _rows(resumed)
    # evaluating during training does not change the training itself
    quiet = tmp_path / "quiet"
    train(make_cfg("experiment.total_frames=60", "experiment.eval_every=0", f"algo={algo}"), quiet)
    assert _rows(quiet) == _rows(full)


#: evaluations at every iteration, and the initial policy's on the final starts too
BACKGROUND_BUDGET = [
    "experiment.total_frames=60",
    "experiment.eval_every=1",
    "experiment.final_eval_episodes=3",
]


def _scalars(run: Path) -> dict[str, str]:
    """Every series the CSV logger wrote (its file's text: steps and values in order)."""
    root = run / "logs"
    return {
        str(p.relative_to(root)): p.read_text()
        for p in sorted(root.rglob("*.csv"))
        if p.name != "time_s.csv"
    }


@pytest.mark.skipif(not fork_available(), reason="needs os.fork")
def test_background_evaluations_are_the_serial_ones(tmp_path, monkeypatch):
    import cimorl.training.experiment as experiment_module

    started = []

    class Counted(experiment_module.BackgroundTask):
        def __init__(self, fn, name="background task"):
            started.append(name)
            super().__init__(fn, name)

    monkeypatch.setattr(experiment_module, "BackgroundTask", Counted)
    for setting in ("false", "true"):
        train(
            make_cfg(*BACKGROUND_BUDGET, f"experiment.eval_background={setting}"),
            tmp_path / setting,
        )
    # the initial policy's two, iterations 1 and 2, the last iteration's beside the final one
    assert started == [f"the evaluation at iteration {i}" for i in (0, 1, 2, 3)]
    serial, background = (
        json.loads((tmp_path / s / "metrics.json").read_text()) for s in ("false", "true")
    )
    for key in ("evaluations", "final_evaluations", "summary"):
        assert serial[key] == background[key], key
    assert _rows(tmp_path / "false") == _rows(tmp_path / "true")
    # the loggers saw the same steps in the same order
    series = _scalars(tmp_path / "false")
    assert any("/eval/" in name for name in series)
    assert series == _scalars(tmp_path / "true")


@pytest.mark.skipif(not fork_available(), reason="needs os.fork")
def test_a_background_evaluation_that_fails_fails_the_run_with_its_traceback(tmp_path, monkeypatch):
    import torch

    from cimorl.training.background import BackgroundError
    from cimorl.training.evaluator import Evaluator

    real = Evaluator.evaluate

    def evaluate(self, algorithm, *, iteration, frames):
        if iteration == 1:
            raise ValueError("the evaluation env broke")
        return real(self, algorithm, iteration=iteration, frames=frames)

    monkeypatch.setattr(Evaluator, "evaluate", evaluate)  # the forked child has it too
    budget = [*BACKGROUND_BUDGET, "experiment.eval_background=true"]
    with pytest.raises(BackgroundError, match=r"iteration 1 failed(.|\n)*the evaluation env broke"):
        train(make_cfg(*budget), tmp_path)
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["run"]
    assert saved["iteration"] >= 1  # the checkpoints before the failure are kept


def test_an_unknown_eval_background_is_refused_before_anything_is_built(tmp_path):
    with pytest.raises(ConfigError, match=r"experiment\.eval_background.*sometimes"):
        Experiment(make_cfg("experiment.eval_background=sometimes"), tmp_path)
    assert not list(tmp_path.iterdir())


@pytest.mark.integration
@pytest.mark.skipif(not fork_available(), reason="needs os.fork")
def test_a_checkpoint_saved_while_its_evaluation_ran_resumes_to_the_same_run(tmp_path, monkeypatch):
    import torch

    budget = [*BACKGROUND_BUDGET, "experiment.eval_background=true"]
    train(make_cfg(*budget), tmp_path / "full")
    experiment = Experiment(make_cfg(*budget), tmp_path / "part")
    real_update = experiment.algorithm.update

    def update(batch):
        if experiment.state.iteration == 2:  # after iteration 1's checkpoint, before its result
            raise RuntimeError("boom")
        return real_update(batch)

    monkeypatch.setattr(experiment.algorithm, "update", update)
    with pytest.raises(RuntimeError, match="boom"):
        experiment.run()
    saved = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=False)["run"]
    assert saved["pending_evaluation"] == {"iteration": 1, "frames": 20}
    assert [e["iteration"] for e in saved["evaluations"]] == [0]
    resume = f"experiment.resume={tmp_path / 'part' / 'checkpoint.pt'}"
    train(make_cfg(*budget, resume), tmp_path / "resumed")
    full, resumed = (
        json.loads((tmp_path / r / "metrics.json").read_text()) for r in ("full", "resumed")
    )
    assert [e["returns"] for e in full["evaluations"]] == [
        e["returns"] for e in resumed["evaluations"]
    ]
    assert full["final_evaluations"] == resumed["final_evaluations"]
    assert _rows(tmp_path / "full") == _rows(tmp_path / "resumed")


def test_the_final_evaluation_compares_initial_and_final_policies_on_its_own_starts(tmp_path):
    cfg = make_cfg(
        "experiment.total_frames=20",
        "experiment.final_eval_episodes=3",
        "env.options.n_agents=3",
        "env.options.n_consumers=2",
    )
    summary = train(cfg, tmp_path)
    data = json.loads((tmp_path / "metrics.json").read_text())
    initial, final = data["final_evaluations"]["initial"], data["final_evaluations"]["final"]
    assert (initial["episodes"], final["episodes"], summary["final_eval_episodes"]) == (3, 3, 3)
    assert (initial["iteration"], final["iteration"]) == (0, 1)
    assert {e["episodes"] for e in data["evaluations"]} == {2}  # the curves keep theirs
    # the summary's numbers are those of the two final-starts evaluations
    for part, ev in (("initial", initial), ("final", final)):
        assert summary[part]["hypervolume"] == ev["metrics"]["hypervolume"]
    # its bounds are measured on its starts: W weights x 3 starts, the evaluation's envs
    x = cfg.experiment
    expected = compute_bounds(
        make_env_factory(cfg.env),
        max_steps=cfg.env.max_steps,
        seed=x.eval_seed,
        episodes=3,
        gamma=cfg.algo.gamma,
        copies=x.eval_weights,
    )
    assert summary["bounds"] == json.loads(json.dumps(expected.to_dict()))
    curves = json.loads((tmp_path / "bounds.json").read_text())
    assert curves != summary["bounds"]  # other starts, other random and scripted levels
    assert summary["vs_scripted"]["episodes"] == 3
    np.testing.assert_allclose(
        summary["vs_scripted"]["scripted_normalised"], expected.scripted_normalised()
    )
    # cimorl-eval of the checkpoint reproduces the final evaluation on its starts and bounds
    again = evaluate_checkpoint(tmp_path / "checkpoint.pt", tmp_path / "eval", plots=False)
    assert again["eval_episodes"] == 3 and again["bounds_source"].startswith("the run's")
    assert again["returns"] == final["returns"] and again["bounds"] == summary["bounds"]


@pytest.mark.integration  # trains a run, then refuses a second one
def test_a_resume_on_other_final_starts_is_refused(tmp_path):
    small = ["env.options.n_agents=3", "env.options.n_consumers=2"]
    stopped = train(
        make_cfg("experiment.final_eval_episodes=3", "experiment.stop_after=1", *small),
        tmp_path / "a",
    )
    assert stopped == {"stopped_at": 1}
    resume = f"experiment.resume={tmp_path / 'a' / 'checkpoint.pt'}"
    with pytest.raises(ConfigError, match=r"initial policy on 3 starts per weight.*=3"):
        Experiment(make_cfg("experiment.final_eval_episodes=4", resume, *small), tmp_path / "b")


@pytest.mark.integration  # trains a run, then refuses a second one
def test_checkpoint_from_another_config_is_refused(tmp_path):
    train(make_cfg(), tmp_path / "a")
    cfg = make_cfg("model.features=8", f"experiment.resume={tmp_path / 'a' / 'checkpoint.pt'}")
    with pytest.raises(
        ConfigError, match=r"different model.features \(32 in the checkpoint, 8 now\)"
    ):
        Experiment(cfg, tmp_path / "b")


def _yaml_layers(group: str, name: str) -> dict:
    """The config file ``group/name`` with its defaults merged in the order Hydra applies them."""
    data = yaml.safe_load((CONF / group / f"{name}.yaml").read_text())
    merged: dict = {}
    for entry in data.get("defaults", []):
        if entry == "_self_" or entry.startswith("/_schema/"):
            continue
        name, _, package = entry.partition("@")
        layer = _yaml_layers(group, name)
        _deep_update(merged, layer if package in ("", "_here_") else {package: layer})
    _deep_update(merged, {k: v for k, v in data.items() if k != "defaults"})
    return merged


def _deep_update(into: dict, layer: dict) -> None:
    """Merge ``layer`` into ``into`` the way Hydra merges config layers (dicts key by key)."""
    for key, value in layer.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _deep_update(into[key], value)
        else:
            into[key] = value


@pytest.mark.parametrize("algo", ALGOS)
def test_composition_equals_the_yaml(algo):
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        cfg = compose("config", overrides=[f"algo={algo}"])
    assert OmegaConf.to_container(cfg.algo) == _yaml_layers("algo", algo)


def test_presets_change_what_they_say_and_nothing_else():
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        base = OmegaConf.to_container(compose("config"))
        paper = OmegaConf.to_container(compose("config", overrides=["+preset=paper"]))
        fast = OmegaConf.to_container(compose("config", overrides=["+preset=throughput"]))
    assert paper == base  # the paper's table is the default
    assert (fast["env"]["num_envs"], fast["algo"]["frames_per_batch"]) == (32, 8000)
    assert (fast["algo"]["minibatch_size"], fast["algo"]["epochs"]) == (2000, 3)
    for group in ("env", "algo"):
        fast[group] = {k: v for k, v in fast[group].items() if v == base[group][k]}
        base[group] = {k: v for k, v in base[group].items() if k in fast[group]}
    assert fast == base


def test_the_guided_presets_are_the_guided_algorithm_relative_actions_and_their_budget():
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        base = OmegaConf.to_container(compose("config"))
        guided = OmegaConf.to_container(compose("config", overrides=["+preset=guided"]))
        cpu60 = OmegaConf.to_container(compose("config", overrides=["+preset=cpu60"]))
        algo = OmegaConf.to_container(compose("config", overrides=["algo=cimorl_guided"]))
    assert guided["algo"] == algo["algo"] and guided["algo"]["expert"]["imitation_steps"] == 100
    relative = {**base["model"], "action_reference": "relative", "action_reach": 1.0}
    assert guided["model"] == cpu60["model"] == relative
    assert guided["experiment"] == {**base["experiment"], "total_frames": 30000}
    assert cpu60["experiment"] == {**base["experiment"], "total_frames": 100000}
    assert cpu60["algo"]["expert"].pop("imitation_steps") == 400  # the study's measured recipe
    assert (cpu60["algo"].pop("alpha_max"), guided["algo"].pop("alpha_max")) == (0.5, 1.0)
    guided["algo"]["expert"].pop("imitation_steps")
    assert cpu60["algo"] == guided["algo"]
    rest = {k: v for k, v in base.items() if k not in ("algo", "model", "experiment")}
    for cfg in (guided, cpu60):  # nothing else moves
        assert {k: v for k, v in cfg.items() if k not in ("algo", "model", "experiment")} == rest


def _cli(*args: str, cwd: Path, code: int = 0) -> str:
    """``cimorl-train`` as a subprocess with TINY's sizes; its exit ``code``; stdout and stderr."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "cimorl.apps.train", *args, *TINY]
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600)
    assert done.returncode == code, done.stderr[-3000:] + done.stdout[-3000:]
    return done.stdout + done.stderr


@pytest.mark.integration
def test_multirun_over_two_seeds_writes_two_job_directories(tmp_path):
    out = _cli("--multirun", "seed=0,1", f"hydra.sweep.dir={tmp_path / 'sweep'}", cwd=tmp_path)
    jobs = sorted(p.name for p in (tmp_path / "sweep").iterdir() if p.is_dir())
    assert jobs == ["0_cimorl_seed0", "1_cimorl_seed1"]
    for job in jobs:
        assert (tmp_path / "sweep" / job / "metrics.json").exists()
    assert out.count("expected utility: initial") == 2


@pytest.mark.integration
def test_submitit_local_launcher_runs(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    _cli(
        "--multirun",
        "hydra/launcher=submitit_local",
        f"hydra.sweep.dir={tmp_path / 'sub'}",
        cwd=tmp_path,
    )
    assert (tmp_path / "sub" / "0_cimorl_seed0" / "metrics.json").exists()


@pytest.mark.integration
def test_a_two_trial_optuna_sweep_maximises_the_conditioned_utility(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper")
    sweep = tmp_path / "optuna"
    out = _cli(
        "--multirun",
        "+sweep=optuna",
        "hydra.sweeper.n_trials=2",
        f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
    )
    values = {}
    for job in ("0_cimorl_seed0", "1_cimorl_seed0"):
        data = json.loads((sweep / job / "metrics.json").read_text())
        values[job] = data["summary"]["final"]["expected_utility_conditioned"]
        assert data["config"]["logger"]["group"] == str(sweep)  # the sweep's wandb group
        assert "algo.lr=" in data["config"]["logger"]["name"]  # the trial's overrides
    results = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    assert results["best_value"] == pytest.approx(max(values.values()))
    assert set(results["best_params"]) == {"algo.lr", "algo.entropy_coeff", "algo.clip_epsilon"}
    assert out.count("conditioned EU:") == 2


@pytest.mark.integration
def test_a_refused_job_of_a_multirun_is_named_and_the_others_run(tmp_path):
    sweep = tmp_path / "sweep"
    out = _cli("--multirun", "seed=-1,0", f"hydra.sweep.dir={sweep}", cwd=tmp_path, code=2)
    assert "seed must be an integer" in out
    last = out.strip().splitlines()[-1]
    assert "1 job(s) of the multirun did not run" in last and "#0 (" in last and "seed=-1)" in last
    assert (sweep / "1_cimorl_seed0" / "metrics.json").exists()
    assert not (sweep / "0_cimorl_seed-1").exists()  # a refused job leaves no directory


@pytest.mark.integration
def test_a_refused_run_leaves_no_directory_and_no_log_line_behind(tmp_path):
    fresh = tmp_path / "fresh"
    _cli(f"hydra.run.dir={fresh}", "seed=-1", cwd=tmp_path, code=2)
    assert not fresh.exists()
    held = tmp_path / "held"  # a finished run's directory: its train.log stays as it was
    held.mkdir()
    (held / "metrics.json").write_text("{}")
    (held / "train.log").write_text("the finished run's log\n")
    out = _cli(f"hydra.run.dir={held}", cwd=tmp_path, code=2)
    assert "already holds a run" in out
    assert (held / "train.log").read_text() == "the finished run's log\n"
    assert sorted(p.name for p in held.iterdir()) == ["metrics.json", "train.log"]


@pytest.mark.integration
@pytest.mark.parametrize("collector", ["multi", "distributed"])
def test_multi_process_collectors_start_two_workers(collector, tmp_path):
    cfg = make_cfg(f"experiment.collector={collector}", "experiment.collector_workers=2")
    summary = Experiment(cfg, tmp_path).run()
    assert summary["frames"] == 40
    assert (tmp_path / "metrics.json").exists()


@pytest.mark.integration
@pytest.mark.parametrize(("collector", "workers"), [("multi", 2), ("async", 1)])
def test_worker_collectors_reproduce_a_seeded_run_and_give_back_the_threads(
    collector, workers, tmp_path
):
    import torch

    def rows(out):
        cfg = make_cfg(
            f"experiment.collector={collector}",
            f"experiment.collector_workers={workers}",
            "experiment.total_frames=60",
            "experiment.checkpoint_every=0",
        )
        experiment = Experiment(cfg, out)
        experiment.run()
        assert torch.get_num_threads() == experiment.threads  # not the collector's count
        lines = (out / "metrics.csv").read_text().splitlines()
        header = lines[0].split(",")
        keep = [i for i, k in enumerate(header) if k != "time_s"]
        return [[line.split(",")[i] for i in keep] for line in lines[1:]]

    first = rows(tmp_path / "a")
    assert len(first) == 3
    assert rows(tmp_path / "b") == first  # the workers' envs and action noise are seeded


@pytest.mark.integration
def test_wandb_logger_runs_offline(quiet_wandb, tmp_path):
    summary = train(make_cfg("logger=wandb"), tmp_path)
    assert math.isfinite(summary["final"]["hypervolume"])
    runs = list((tmp_path).rglob("offline-run-*"))
    assert runs, "wandb wrote no offline run"


@pytest.mark.integration
def test_a_failing_run_keeps_its_last_checkpoint_intact(tmp_path, monkeypatch):
    import torch

    experiment = Experiment(make_cfg("experiment.total_frames=60"), tmp_path)
    real_update = experiment.algorithm.update

    def update(batch):
        if experiment.state.iteration == 2:
            raise RuntimeError("boom")
        return real_update(batch)

    monkeypatch.setattr(experiment.algorithm, "update", update)
    with pytest.raises(RuntimeError, match="boom"):
        experiment.run()
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert state["run"]["iteration"] == 1 and state["run"]["frames"] == 20
    assert not list(tmp_path.glob("*.tmp"))
    resumed = train(
        make_cfg("experiment.total_frames=60", f"experiment.resume={tmp_path / 'checkpoint.pt'}"),
        tmp_path / "r",
    )
    assert resumed["iterations"] == 3


def test_identical_weights_get_identical_evaluation_returns(tmp_path):
    import torch

    experiment = Experiment(make_cfg(), tmp_path)
    experiment.evaluator.weights = torch.full((4, 6), 1 / 6)
    returns = experiment.evaluate()["returns"]
    assert all(r == returns[0] for r in returns)  # only the weight may change a return


def test_batches_must_hold_whole_episodes(tmp_path):
    with pytest.raises(ConfigError, match=r"multiple of env.num_envs x env.max_steps"):
        Experiment(make_cfg("algo.frames_per_batch=30"), tmp_path)
    with pytest.raises(ConfigError, match="collector_workers"):
        Experiment(
            make_cfg(
                "env.num_envs=3",
                "algo.frames_per_batch=30",
                "experiment.total_frames=60",
                "experiment.collector=multi",
            ),
            tmp_path,
        )
    with pytest.raises(ConfigError, match="eval_weights"):
        Experiment(make_cfg("experiment.eval_weights=64"), tmp_path)


def test_pettingzoo_copies_differ_and_building_them_leaves_the_global_rng_alone():
    import torch

    from cimorl.envs import ResourceAssignmentParallelEnv

    torch.manual_seed(0)
    expected = torch.rand(2)
    torch.manual_seed(0)
    ResourceAssignmentParallelEnv()
    assert torch.equal(torch.rand(2), expected)
    env = make_env_factory(make_cfg("env=pettingzoo", "env.num_envs=3").env)(3, 0)
    obs = env.reset()["agents", "observation"]  # [3, N, D]
    assert not torch.equal(obs[0], obs[1]) and not torch.equal(obs[1], obs[2])
    env.close()


@pytest.mark.integration
def test_a_short_run_visibly_learns(tmp_path):
    """The final policy beats the initial one on the same evaluation weights and seeds."""
    cfg = make_cfg(
        "env.num_envs=4",
        "env.max_steps=50",
        "algo.frames_per_batch=200",
        "algo.minibatch_size=100",
        "algo.epochs=4",
        "experiment.total_frames=4000",
        "experiment.eval_weights=8",
        "experiment.checkpoint_every=0",
    )
    summary = train(cfg, tmp_path)
    initial, final = summary["initial"], summary["final"]
    # on returns normalised between the random policy (0) and the best (1): the untrained
    # policy's agents pile up in the centre and collide far more than random ones; a short run
    # cuts the collisions, the objective the Tchebycheff utility is held back by
    assert final["expected_utility"] > initial["expected_utility"] + 0.1
    evaluations = json.loads((tmp_path / "metrics.json").read_text())["evaluations"]
    collision = [np.mean(np.asarray(e["normalised_returns"])[:, 4]) for e in evaluations]
    assert collision[-1] > collision[0] + 0.5


def test_a_pettingzoo_env_that_ends_its_own_episodes_trains_and_evaluates(tmp_path):
    """Agents crash at random steps (CrazyRL-style): nothing steps a finished PettingZoo env."""
    from cimorl.training import evaluate_checkpoint

    cfg = make_cfg(
        "env=pettingzoo",
        "env.num_envs=2",
        "env.options.import_path=cimorl.testing:ChaseParallelEnv",
        "+env.options.kwargs.crash_probability=0.3",
        "+env.options.kwargs.max_steps=10",
        "experiment.eval_weights=2",
    )
    summary = train(cfg, tmp_path / "run")
    assert summary["frames"] == 40 and math.isfinite(summary["final"]["expected_utility"])
    result = evaluate_checkpoint(tmp_path / "run" / "checkpoint.pt", tmp_path / "eval", plots=False)
    assert np.isfinite(np.asarray(result["returns"])).all()
    assert result["critic"] is None  # no privileged state: no shared start for the critic front
