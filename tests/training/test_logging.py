"""What a run logs: wandb's offline run read back from its ``.wandb`` file, the CSV logger's files."""

from __future__ import annotations

import json
import struct
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from _common import make_cfg

from cimorl.training import train
from cimorl.training.hooks import evaluation_scalars, training_scalars
from cimorl.training.report import conditioned_utility

#: the resource scenario at TINY's sizes: 3 agents, 2 consumers
SMALL = ["env.options.n_agents=3", "env.options.n_consumers=2"]


def _records(path: Path):
    """The protobuf records of a ``.wandb`` file (LevelDB's log format: 32 KiB blocks of chunks
    with a 7-byte header, ``checksum, length, type``; type 1 a whole record, 2-4 its pieces)."""
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    assert data[:4] == b":W&B", "not a wandb transaction log"
    pos, block, pieces = 7, 32768, b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # the block's tail is padding
            pos += block - pos % block
            continue
        _checksum, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        pieces += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # a full record, or the last piece of one
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pieces)
            pieces = b""
            yield record


def _items(items) -> dict:
    """``{key: value}`` of history or summary items; media (``nested_key``) as nested dicts."""
    out: dict = {}
    for item in items:
        path = [item.key] if item.key else list(item.nested_key)
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = json.loads(item.value_json)
    return out


def _read_offline_run(root: Path) -> dict:
    """History rows, summary, run settings, metric definitions and artifacts of the one run.

    wandb's service may still be writing the file when ``finish()`` returns: it is read again
    until it holds the run's ``exit`` record.
    """
    (path,) = root.rglob("offline-run-*/run-*.wandb")
    for _ in range(120):
        records = list(_records(path))
        if any(r.WhichOneof("record_type") == "exit" for r in records):
            break
        time.sleep(0.5)
    else:
        raise AssertionError(f"{path} never got its exit record")
    run = {"history": [], "summary": {}, "metrics": [], "artifacts": [], "info": None}
    for record in records:
        kind = record.WhichOneof("record_type")
        if kind == "history":
            run["history"].append(_items(record.history.item))
        elif kind == "summary":
            run["summary"].update(_items(record.summary.update))
        elif kind == "run":
            run["info"] = record.run
        elif kind == "metric":
            run["metrics"].append(record.metric)
        elif kind == "artifact":
            run["artifacts"].append((record.artifact.name, record.artifact.type))
    return run


@pytest.mark.integration
def test_an_offline_wandb_run_is_filed_named_and_has_one_row_per_step(quiet_wandb, tmp_path):
    out = tmp_path / "run"
    cfg = make_cfg(
        "logger=wandb",
        "logger.group=sweep-a",
        "logger.tags=[tiny,test]",
        "logger.name=lr-small",
        "logger.notes=read back",
        "logger.checkpoint_artifact=true",
        "experiment.plots=true",
        *SMALL,
    )
    summary = train(cfg, out)
    names = summary["objectives"]
    assert names[0] == "consumer 1" and len(names) == 4
    run = _read_offline_run(out)

    info = run["info"]
    assert (info.display_name, info.run_group, info.notes) == ("lr-small", "sweep-a", "read back")
    assert list(info.tags) == ["tiny", "test"] and info.project == "cimorl"
    # frames are every metric's x-axis
    axes = {(m.name, m.glob_name, m.step_metric) for m in run["metrics"]}
    assert ("frames", "", "") in axes and ("", "*", "frames") in axes

    # 2 iterations of 20 frames, evaluations at 0 and 40: one row per step, not one per scalar
    history = run["history"]
    assert [row["frames"] for row in history] == [0, 20, 40]
    train_keys = {f"train/return/{n}" for n in names} | {"train/loss_critic", "train/time_s"}
    eval_keys = {
        f"eval/{part}/{n}" for part in ("normalised", "return", "random") for n in names
    } | {"eval/hypervolume", "eval/expected_utility", "eval/expected_utility_conditioned"}
    assert train_keys <= set(history[1]) and not eval_keys & set(history[1])
    assert eval_keys <= set(history[0]) and (train_keys | eval_keys) <= set(history[2])
    assert not any(k.startswith("train/return_obj") or k == "train/frames" for k in history[2])
    # the random level is a constant series (the run's bounds), beside the returns
    bounds = json.loads((out / "bounds.json").read_text())
    for row in (history[0], history[2]):
        assert [row[f"eval/random/{n}"] for n in names] == pytest.approx(bounds["low"])

    # the front and objectives plots at every evaluation, all four figures at the end
    media = Counter(
        k.split("/")[-1] for row in history for k, v in row.items() if isinstance(v, dict)
    )
    images = [
        {k for k, v in row.items() if isinstance(v, dict) and v.get("_type") == "image-file"}
        for row in history
    ]
    assert images == [
        {"plots/front", "plots/objectives"},
        set(),
        {"plots/front", "plots/objectives", "plots/critic_front", "plots/learning_curves"},
    ]
    assert media["front"] == 2 + 2  # the eval/front table and the plots/front image, twice
    assert len(list((out / "wandb").glob("offline-run-*/files/media/images/**/*.png"))) == 6

    # the final metrics are the run's summary; the checkpoint is an artifact
    for part in ("initial", "final"):
        for metric, value in summary[part].items():
            assert run["summary"][f"{part}/{metric}"] == pytest.approx(value), metric
    assert run["summary"]["frames"] == 40
    assert [a for a in run["artifacts"] if a[1] == "model"] == [
        ("checkpoint-cimorl-resource-0", "model")
    ]


def test_the_csv_logger_takes_the_same_names(tmp_path):
    summary = train(make_cfg(*SMALL), tmp_path)
    scalars = tmp_path / "logs" / "cimorl_resource_seed0" / "scalars"
    for name in summary["objectives"]:
        for level in ("normalised", "random", "scripted"):
            assert (scalars / f"eval/{level}/{name}.csv").exists(), (level, name)
        assert (scalars / f"train/return/{name}.csv").exists(), name
    lines = (scalars / "eval" / "expected_utility_conditioned.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in lines] == ["0", "40"]
    data = json.loads((tmp_path / "metrics.json").read_text())
    final = data["summary"]["final"]["expected_utility_conditioned"]
    assert float(lines[-1].split(",")[1]) == pytest.approx(final)
    assert data["evaluations"][-1]["metrics"]["expected_utility_conditioned"] == final
    # the scripted controller's level, from the same starts, and the run against it
    versus = data["summary"]["vs_scripted"]
    assert versus["scripted_normalised"] == data["summary"]["bounds"]["scripted_normalised"]
    assert versus["expected_utility_conditioned"] == final
    assert 0 <= versus["objectives_above"] <= len(summary["objectives"])


def test_the_conditioned_utility_scores_each_weight_at_its_own_return():
    weights = np.array([[0.5, 0.5], [0.8, 0.2]])
    returns = np.array([[0.4, 0.4], [1.0, 0.0]])  # the second weight's policy ignores objective 2
    # min_i w_i J_i + rho sum_i J_i per weight: (0.2 + 0.08, 0.0 + 0.1) / 2 with rho 0.1
    assert conditioned_utility(returns, weights, rho=0.1) == pytest.approx((0.28 + 0.1) / 2)
    # each weight is scored at its own row: the same returns given to the other weights differ
    swapped = conditioned_utility(returns[::-1], weights, rho=0.1)
    assert swapped == pytest.approx((0.0 + 0.1 + 0.08 + 0.08) / 2)
    with pytest.raises(ValueError, match=r"returns \(2, 2\) and weights \(3, 2\)"):
        conditioned_utility(returns, np.ones((3, 2)) / 2, rho=0.0)


def test_scalars_are_named_by_objective():
    row = {"loss_actor": 1.0, "return_obj0": 2.0, "return_obj1": 3.0, "frames": 20.0}
    assert training_scalars(row, ["consumer 1", "collision"]) == {
        "train/loss_actor": 1.0,
        "train/return/consumer 1": 2.0,
        "train/return/collision": 3.0,
    }
    evaluation = {
        "metrics": {"hypervolume": 0.5, "front": [[0.0, 1.0]]},
        "returns": [[1.0, -2.0], [3.0, -4.0]],
        "normalised_returns": [[0.0, 1.0], [0.5, 0.5]],
    }
    scalars = evaluation_scalars(evaluation, ["a", "b"], {"random": [0.5, -6.0]})
    assert scalars == {
        "eval/hypervolume": 0.5,
        "eval/normalised/a": 0.25,
        "eval/normalised/b": 0.75,
        "eval/return/a": 2.0,
        "eval/return/b": -3.0,
        "eval/random/a": 0.5,
        "eval/random/b": -6.0,
    }
