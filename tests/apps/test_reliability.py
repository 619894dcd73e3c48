"""Nothing lost, nothing silent: every expected failure is one paragraph, exit code 2, no file changed.

The entry points run in-process (Hydra's logging left out so that pytest sees the records); each
case asserts the message, the exit code and that the files already there are untouched. The
SIGINT case runs ``cimorl-train`` as a subprocess and resumes it to the uninterrupted result.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import re
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from _common import TINY, make_cfg, tiered
from omegaconf import OmegaConf

from cimorl.apps import evaluate as eval_app
from cimorl.apps import train as train_app
from cimorl.testing import ChaseParallelEnv
from cimorl.training import train

QUIET = ["hydra/job_logging=none", "hydra/hydra_logging=none"]


class SixRewardsForThree(ChaseParallelEnv):
    """A PettingZoo env whose ``reward_space`` says 3 objectives while it returns 6."""

    def __init__(self) -> None:
        super().__init__(num_objectives=6)
        box = gymnasium.spaces.Box(-np.inf, 0.0, (3,), np.float32)
        self.reward_spaces = {a: box for a in self.possible_agents}
        self.reward_space = self.reward_spaces.__getitem__


def _snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _fails(app, argv: list[str], monkeypatch, caplog, root: Path) -> str:
    """Run ``app.main()`` with ``argv``; assert exit code 2, one error record, nothing changed."""
    before = _snapshot(root)
    monkeypatch.setattr(sys, "argv", ["cimorl", *argv, *QUIET])
    caplog.clear()
    with caplog.at_level(logging.INFO), pytest.raises(SystemExit) as exit_info:
        app.main()
    assert exit_info.value.code == 2, caplog.text
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1, caplog.text  # one paragraph
    assert errors[0].exc_info is None and "Traceback" not in caplog.text
    assert _snapshot(root) == before  # nothing written, nothing overwritten
    return errors[0].getMessage()


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A finished tiny run (seed 0): its directory holds checkpoint.pt and metrics.json."""
    out = tmp_path_factory.mktemp("run")
    train(make_cfg(), out)
    return out


TRAIN_CASES = {
    "num_envs=0": (["env.num_envs=0"], r"env.num_envs must lie in \[1"),
    "one agent": (["env.options.n_agents=1"], "n_agents must be >= 2"),
    "negative lr": (["algo.lr=-1"], r"algo.lr must lie in \(0.0"),
    "gamma 2": (["algo.gamma=2.0"], r"algo.gamma must lie in \(0.0, 1.0\]"),
    "unknown algo key with +": (["+algo.learning_rate=0.1"], "learning_rate"),
    "device banana": (["experiment.device=banana"], "is not a device"),
    "collector foo": (["experiment.collector=foo"], "experiment.collector must be one of"),
    "eval actions": (["experiment.eval_actions=greedy"], "experiment.eval_actions must be one of"),
    "checkpoint_every -1": (["experiment.checkpoint_every=-1"], "checkpoint_every must lie"),
    "eval_every -1": (["experiment.eval_every=-1"], "eval_every must lie"),
    "stop_after 0": (["experiment.stop_after=0"], "stop_after must lie"),
    "kmeans 0": (["experiment.kmeans_clusters=0"], "kmeans_clusters must lie"),
    "eval_episodes 0": (["experiment.eval_episodes=0"], "eval_episodes must lie"),
    "eval_weights too many": (["experiment.eval_weights=64"], "eval_weights"),
    "ref_point of the wrong size": (["experiment.ref_point=[0.0,0.0]"], "2 entries"),
    "max_steps twice": (["+env.options.max_steps=100"], "duplicates env.max_steps"),
    "dt nan": (["+env.options.dt=nan"], "dt"),
    "seed too large": (["seed=4294967296"], "seed must be an integer"),
    "frames not a multiple": (["experiment.total_frames=50"], "multiple of algo.frames_per_batch"),
    "huge team": (
        ["env=attack_defend", "env.options.n_agents=10000", "env.num_envs=2"],
        "MB|GB|memory|size",
    ),
    "no GPU": (["experiment.device=cuda"], "CUDA"),
    "rewards beyond the reward space": (  # this module is importable under pytest
        ["env=pettingzoo", f"env.options.import_path={__name__}:SixRewardsForThree"],
        r"reward of agent 'chaser_0' has shape \(6,\), expected \(3,\)",
    ),
}


@pytest.mark.parametrize("case", sorted(TRAIN_CASES))
def test_bad_training_input_is_one_paragraph_and_exit_2(case, tmp_path, monkeypatch, caplog):
    if case == "no GPU" and torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    overrides, message = TRAIN_CASES[case]
    argv = [*TINY, f"hydra.run.dir={tmp_path / 'out'}", *overrides]
    text = _fails(train_app, argv, monkeypatch, caplog, tmp_path)
    assert re.search(message, text), text
    assert not (tmp_path / "out" / "checkpoint.pt").exists()


def test_a_finished_run_is_never_overwritten(run, monkeypatch, caplog):
    text = _fails(train_app, [*TINY, f"hydra.run.dir={run}"], monkeypatch, caplog, run)
    assert "already holds a run" in text and "experiment.overwrite=true" in text


def test_an_unwritable_output_directory_is_refused(tmp_path, monkeypatch, caplog):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    argv = [*TINY, f"hydra.run.dir={blocker / 'out'}"]
    text = _fails(train_app, argv, monkeypatch, caplog, tmp_path)
    assert "cannot be created" in text and "is a file" in text


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        (["seed=5"], "seed (0 in the checkpoint, 5 now)"),
        (["experiment.weights_seed=3"], "experiment.weights_seed"),
        (["model.features=8"], "model.features (32 in the checkpoint, 8 now)"),
        (["experiment.total_frames=60"], "experiment.total_frames"),
    ],
)
def test_resuming_into_another_run_is_refused(run, overrides, field, tmp_path, monkeypatch, caplog):
    argv = [
        *TINY,
        f"hydra.run.dir={tmp_path / 'resumed'}",
        f"experiment.resume={run / 'checkpoint.pt'}",
        *overrides,
    ]
    text = _fails(train_app, argv, monkeypatch, caplog, run.parent)
    assert field in text and "a resumed run must be the same run" in text


def _corrupt_files(run: Path, root: Path) -> dict[str, Path]:
    data = (run / "checkpoint.pt").read_bytes()
    flipped = bytearray(data)
    for i in range(len(data) // 3, len(data) // 3 + 64):
        flipped[i] ^= 0xFF
    files = {"flipped": root / "flipped.pt", "foreign zip": root / "foreign.zip"}
    files["flipped"].write_bytes(bytes(flipped))
    with zipfile.ZipFile(files["foreign zip"], "w") as z:
        z.writestr("hello.txt", "a zip, not a torch file")
    truncated = root / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    files["truncated"] = truncated
    other = torch.load(run / "checkpoint.pt", weights_only=False)
    other["config"]["env"] = OmegaConf.to_container(make_cfg("env=attack_defend").env)
    torch.save(other, root / "other_scenario.pt")  # weights of another scenario
    files["other scenario"] = root / "other_scenario.pt"
    other = torch.load(run / "checkpoint.pt", weights_only=False)
    other["config"]["algo"] = OmegaConf.to_container(make_cfg("algo=momappo").algo)
    torch.save(other, root / "other_algorithm.pt")  # CIMORL's networks under MOMAPPO's name
    files["other algorithm"] = root / "other_algorithm.pt"
    return files


FOREIGN = {
    "flipped": "flipped.pt",
    "foreign zip": "foreign.zip",
    "truncated": "truncated.pt",
    "other scenario": "another scenario|do not fit",
    "other algorithm": "algo.algorithm='momappo'.*networks.agents.weights",
}


#: one corrupt file and one foreign run in the default tier, the others in integration's
@pytest.mark.parametrize("which", tiered(sorted(FOREIGN), ("truncated", "other algorithm")))
def test_corrupt_or_foreign_checkpoints_are_one_paragraph(
    which, run, tmp_path, monkeypatch, caplog
):
    path = _corrupt_files(run, tmp_path)[which]
    text = _fails(
        eval_app, [f"checkpoint={path}", f"out={tmp_path / 'eval'}"], monkeypatch, caplog, tmp_path
    )
    assert re.search(FOREIGN[which], text), text
    if not which.startswith("other"):  # resuming from it is refused the same way
        argv = [*TINY, f"hydra.run.dir={tmp_path / 'r'}", f"experiment.resume={path}"]
        _fails(train_app, argv, monkeypatch, caplog, tmp_path)


EVAL_CASES = {  # the run's env has 6 objectives
    "ref_point of the wrong size": (
        ["ref_point=[0.0,0.0]"],
        r"ref_point has 2 entries, the env 6 objectives",
    ),
    "ref_point with NaN": (["ref_point=[nan,0,0,0,0,0]"], r"ref_point must be finite numbers"),
    "no GPU": (["device=cuda"], r"device='cuda': no CUDA device on this machine; use cpu"),
}


@pytest.mark.parametrize("case", sorted(EVAL_CASES))
def test_bad_evaluation_input_is_one_paragraph_and_exit_2(case, run, tmp_path, monkeypatch, caplog):
    if case == "no GPU" and torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    overrides, message = EVAL_CASES[case]
    argv = [f"checkpoint={run / 'checkpoint.pt'}", f"out={tmp_path / 'eval'}", *overrides]
    text = _fails(eval_app, argv, monkeypatch, caplog, tmp_path)
    assert re.search(message, text), text
    assert not (tmp_path / "eval" / "metrics.json").exists()


def test_cimorl_eval_without_a_checkpoint_says_what_is_missing(tmp_path, monkeypatch, caplog):
    text = _fails(eval_app, [f"out={tmp_path / 'eval'}"], monkeypatch, caplog, tmp_path)
    assert "checkpoint is required" in text


def test_a_full_disk_says_so_and_leaves_no_partial_file(tmp_path, monkeypatch):
    from cimorl.training import save_checkpoint

    def full(obj, f, *args, **kwargs):
        Path(f).write_bytes(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc:778] . unexpected pos 470784")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(OSError, match="No space left on device") as err:
        save_checkpoint(tmp_path / "c.pt", {"config": {}, "algorithm": {}, "run": {}})
    assert "partial file was removed" in str(err.value)
    assert not list(tmp_path.iterdir())


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return [{k: v for k, v in r.items() if k != "time_s"} for r in csv.DictReader(f)]


@pytest.mark.integration
def test_sigint_saves_the_iteration_says_one_line_and_resumes_to_the_same_result(tmp_path):
    budget = ["experiment.total_frames=600", "experiment.eval_every=0"]  # 30 iterations
    run = tmp_path / "interrupted"
    cmd = [sys.executable, "-m", "cimorl.apps.train", *TINY, *budget, f"hydra.run.dir={run}"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path
    )
    try:
        deadline = time.monotonic() + 120
        while not (run / "checkpoint.pt").exists():  # the first iteration is done
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    text = out + err  # Hydra logs to stdout
    assert proc.returncode == 130, text
    assert "Traceback" not in text and "KeyboardInterrupt" not in text
    stopped = [line for line in text.splitlines() if "stopped after iteration" in line]
    assert len(stopped) == 1, text
    iteration = torch.load(run / "checkpoint.pt", weights_only=False)["run"]["iteration"]
    assert 1 <= iteration < 30 and f"stopped after iteration {iteration} " in stopped[0]
    # the saved iteration resumes exactly into the uninterrupted run
    resumed = tmp_path / "resumed"
    train(make_cfg(*budget, f"experiment.resume={run / 'checkpoint.pt'}"), resumed)
    full = tmp_path / "full"
    train(make_cfg(*budget), full)
    assert _rows(resumed / "metrics.csv") == _rows(full / "metrics.csv")
    a, b = (json.loads((d / "metrics.json").read_text()) for d in (full, resumed))
    assert a["summary"]["final"] == b["summary"]["final"]
    with (resumed / "metrics.csv").open() as f:
        times = [float(r["time_s"]) for r in csv.DictReader(f)]
    assert times == sorted(times)  # the clock continues across the resume
