"""The quality study: does CIMORL learn every objective, and a front, and beat the scripted controller?

Run a study of named configs x seeds, each job a ``cimorl-train`` run in this process (compose
API) in ``OUT/<config>/seed<k>/``::

    python benchmarks/quality_run.py --out outputs/study --seeds 0 1 2 \\
        --study base=+preset=cpu60 --study ws=+preset=cpu60 algo.policy_signal=weighted_sum
    python benchmarks/quality_run.py --out outputs/study --study configs.yaml --seeds 0 1 --jobs 2
    python benchmarks/quality_run.py --read outputs/study        # only summarise what finished
    python benchmarks/quality_run.py --read outputs/run          # one run directory: its criteria

``--study NAME=override override ...`` (repeatable; ``NAME`` alone: no overrides) or ``--study
FILE`` (YAML or JSON: ``{name: [overrides]}``, a string of overrides or null per name); without
``--study`` one config, ``default``. Overrides after the options (after ``--`` when the last
option is ``--study``, which would take them as its own) apply to every config, a config's own
win over them, ``--seeds`` over both; ``--frames``, ``--eval-every`` and
``--threads`` set ``experiment.total_frames``, ``experiment.eval_every`` and
``experiment.threads`` when given (else the config's).

**Resumable**: a job whose ``metrics.json`` holds ``final_evaluations`` is skipped; a job killed
mid-way resumes from its ``checkpoint.pt`` (``experiment.resume``: the run continues exactly,
``docs/training.md``), or restarts when it wrote none. A job directory remembers its overrides
(``study_job.json``): a config renamed onto another's directory is refused, not mixed up.
``--jobs 2`` runs two jobs at once, each in its own process with ``OMP_NUM_THREADS=1``.

It reads each run's **final** evaluation (``metrics["final_evaluations"]``, the
``experiment.final_eval_episodes`` starts, and the summary's ``initial``, ``final`` and
``vs_scripted`` on the same starts) and writes, to stdout and ``OUT/study.md``, per config the
mean ± 95 % t-interval over seeds of each objective at the weight favouring it, collision and
connectivity at their worst weight, both expected utilities, the hypervolume, the critic front's
distinct points and the objectives above the script, with a **scripted** and a **random** row on
the same starts; then the targets (:func:`targets`) held or missed, and ``OUT/curves.png``
(each objective at its favouring weight against frames, mean over seeds, the script dashed).

A single run directory (``--read RUN``) also gets issue 9's criteria (:func:`criteria`), from the
same final evaluation:

1. **deliveries**: at the evaluation weight that favours each delivery objective, that
   objective's normalised return ends above the initial policy's;
2. **collision**: the normalised collision return (mean over the evaluation weights) improves;
3. **j_max balance**: after the first tenth of the run no objective is the worst weighted one for
   more than 60 % of the samples (``j_max_hist_*`` averaged over those iterations);
4. **critic front**: the paper's critic front after k-means has at least 5 points;
5. **spread**: the final rollouts at the evaluation weights spread, normalised per-objective
   range across weights >= 0.2, on at least half of the objectives.

With ``--sample`` each finished run's checkpoint is also evaluated with sampled actions (written
to ``quality.json`` beside its ``metrics.json``; the targets use the mean-action evaluation).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: the resource scenario's objectives: deliveries of each type, then collision and connectivity
COLLISION = -2
#: the safety objectives the targets read by name
SAFETY = ("collision", "connectivity")
#: a config's name: one directory level under OUT
_NAME = re.compile(r"[A-Za-z0-9][\w.\-]*")
#: a token NAME=KEY=VALUE (or NAME=+KEY=VALUE): a config, never a valid override
_SECOND_CONFIG = re.compile(r"[A-Za-z0-9][\w.\-]*=[+~]*[A-Za-z_][\w.\-/@]*=.*")
#: the jobs' own record of what they were asked to run
JOB_FILE = "study_job.json"


# ---------------------------------------------------------------------------- configs and jobs
def parse_study(specs: list[list[str]] | None) -> dict[str, list[str]]:
    """``--study`` entries as ``{name: overrides}`` (``default: []`` when there are none)."""
    if not specs:
        return {"default": []}
    study: dict[str, list[str]] = {}
    for tokens in specs:
        first = tokens[0]
        if (
            len(tokens) == 1
            and "=" not in first
            and Path(first).suffix in (".yaml", ".yml", ".json")
        ):
            entries = load_study_file(Path(first))
        else:
            name, _, rest = first.partition("=")
            entries = {name: [o for t in (rest, *tokens[1:]) if t for o in shlex.split(t)]}
            for token in entries[name]:
                if _SECOND_CONFIG.fullmatch(token):  # "b=algo=x": a second config, not an override
                    raise ValueError(
                        f"--study {name}: {token!r} names another config; give each config its "
                        f"own --study (--study {first} --study {token})"
                    )
        for name, overrides in entries.items():
            if not _NAME.fullmatch(name):
                raise ValueError(
                    f"--study config name {name!r} must be letters, digits, '_', '.' or '-' "
                    "(it names a directory), e.g. --study base=+preset=cpu60"
                )
            if name in study:
                raise ValueError(f"--study names the config {name!r} twice")
            study[name] = overrides
    return study


def load_study_file(path: Path) -> dict[str, list[str]]:
    """A YAML or JSON file ``{name: [overrides] | "overrides" | null}`` as ``{name: overrides}``."""
    import yaml

    if not path.is_file():
        raise ValueError(f"--study file {str(path)!r} does not exist")
    text = path.read_text()
    data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    if not isinstance(data, dict) or not data:
        raise ValueError(
            f"--study file {str(path)!r} must map config names to overrides, got {type(data).__name__}"
        )
    out = {}
    for name, value in data.items():
        if value is None:
            value = []
        elif isinstance(value, str):
            value = shlex.split(value)
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ValueError(
                f"--study file {str(path)!r}: config {name!r} must list its overrides as strings, "
                f"got {value!r}"
            )
        out[str(name)] = value
    return out


def _key(override: str) -> str:
    """The key an override sets (``+preset=cpu60`` -> ``preset``)."""
    return override.split("=", 1)[0].lstrip("+~")


def merge_overrides(*groups: list[str]) -> list[str]:
    """The overrides of ``groups`` in order, a later one replacing an earlier one of its key."""
    merged: dict[str, str] = {}
    for group in groups:
        for override in group:
            merged.pop(_key(override), None)
            merged[_key(override)] = override
    return list(merged.values())


@dataclass(frozen=True)
class Job:
    """One training run of the study: a config at a seed, in its own directory."""

    config: str
    seed: int
    out: Path
    overrides: tuple[str, ...]

    @property
    def label(self) -> str:
        return f"{self.config}/seed{self.seed}"


def study_jobs(
    out: Path, study: dict[str, list[str]], seeds: list[int], common: list[str]
) -> list[Job]:
    """Every config x seed, ``OUT/<config>/seed<k>``, with its full list of overrides."""
    return [
        Job(
            name,
            seed,
            out / name / f"seed{seed}",
            tuple(merge_overrides(common, own, [f"seed={seed}"])),
        )
        for name, own in study.items()
        for seed in seeds
    ]


def finished(run: Path) -> bool:
    """Whether ``run`` holds a finished run: a ``metrics.json`` with the final evaluation."""
    try:
        metrics = json.loads((run / "metrics.json").read_text())
    except (OSError, ValueError):
        return False
    return bool((metrics.get("final_evaluations") or {}).get("final"))


def train_run(out: Path, overrides: list[str]) -> None:
    """``cimorl-train`` with ``overrides`` in this process, writing into ``out``."""
    from hydra import compose, initialize_config_module

    from cimorl.apps.config import register_configs
    from cimorl.training import train

    register_configs()
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        cfg = compose("config", overrides=["experiment.progress=false", *overrides])
    train(cfg, out)


def _quoted(path: Path) -> str:
    """``path`` as a quoted Hydra override value."""
    return "'" + str(path).replace("\\", "\\\\").replace("'", "\\'") + "'"


def check_record(job: Job) -> None:
    """Refuse a job directory that holds a run of other overrides (a renamed or edited config)."""
    record = job.out / JOB_FILE
    if not record.exists():
        return
    before = json.loads(record.read_text()).get("overrides")
    if before != list(job.overrides):
        raise ValueError(
            f"{job.out} holds a run of overrides {before}, the study now asks "
            f"{list(job.overrides)}: delete the directory or give the config another name"
        )


def _refused(job: Job) -> bool:
    """Whether :func:`check_record` refuses ``job``."""
    try:
        check_record(job)
    except ValueError:
        return True
    return False


def run_job(job: Job) -> str:
    """Train, resume or skip ``job``: ``"skipped"``, ``"resumed"`` or ``"trained"``."""
    check_record(job)
    if finished(job.out):
        return "skipped"
    job.out.mkdir(parents=True, exist_ok=True)
    asked = {"config": job.config, "seed": job.seed, "overrides": list(job.overrides)}
    (job.out / JOB_FILE).write_text(json.dumps(asked, indent=2))
    checkpoint = job.out / "checkpoint.pt"
    if checkpoint.exists():
        train_run(job.out, [*job.overrides, f"experiment.resume={_quoted(checkpoint.resolve())}"])
        return "resumed"
    train_run(job.out, [*job.overrides, "experiment.overwrite=true"])
    return "trained"


def run_jobs(jobs: list[Job], parallel: int = 1) -> tuple[dict[str, str], dict[str, str]]:
    """Run ``jobs`` (``parallel`` processes at once, else here); ``(statuses, failures)``."""
    from cimorl.errors import Interrupted

    statuses: dict[str, str] = {}
    failures: dict[str, str] = {}
    todo = []
    for job in jobs:
        try:
            check_record(job)
        except ValueError as err:
            failures[job.label] = str(err)
            continue
        if finished(job.out):
            statuses[job.label] = "skipped"
        else:
            todo.append(job)
    if parallel <= 1:
        for job in todo:
            print(f"[study] {job.label}: {' '.join(job.overrides)}", flush=True)
            try:
                statuses[job.label] = run_job(job)
            except Interrupted:
                raise
            except Exception as err:  # one failed job does not stop the others
                failures[job.label] = f"{type(err).__name__}: {err}"
                print(f"[study] {job.label} failed: {failures[job.label]}", flush=True)
        return statuses, failures
    running: list[tuple[Job, str, subprocess.Popen]] = []
    try:
        while todo or running:
            while todo and len(running) < parallel:
                job = todo.pop(0)
                status = "resumed" if (job.out / "checkpoint.pt").exists() else "trained"
                running.append((job, status, _spawn(job)))
            time.sleep(0.5)
            for entry in list(running):
                job, status, proc = entry
                if proc.poll() is None:
                    continue
                running.remove(entry)
                if proc.returncode == 0:
                    statuses[job.label] = status
                else:
                    log = job.out.parent / f"seed{job.seed}.log"
                    failures[job.label] = f"exit code {proc.returncode}, see {log}"
                print(f"[study] {job.label}: {statuses.get(job.label, 'failed')}", flush=True)
    except KeyboardInterrupt:  # the children got the signal too: each saves its checkpoint
        for _, _, proc in running:
            proc.wait()
        raise
    return statuses, failures


def _spawn(job: Job) -> subprocess.Popen:
    """``job`` in its own Python process, one OpenMP thread, its output in ``seed<k>.log``."""
    job.out.parent.mkdir(parents=True, exist_ok=True)
    print(f"[study] {job.label} started: {' '.join(job.overrides)}", flush=True)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--job", str(job.out)]
    cmd += ["--job-config", job.config, "--job-seed", str(job.seed), "--", *job.overrides]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with (job.out.parent / f"seed{job.seed}.log").open("w") as log:  # the child keeps its copy
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)


# ---------------------------------------------------------------------------- one run's numbers
def _metrics(run: Path) -> dict[str, Any]:
    """A finished run's ``metrics.json``; refused without its final evaluation."""
    metrics = json.loads((run / "metrics.json").read_text())
    if not (metrics.get("final_evaluations") or {}).get("final"):
        raise ValueError(
            f"{run / 'metrics.json'} has no final_evaluations: the run did not finish, or "
            "predates experiment.final_eval_episodes (train it again)"
        )
    return metrics


def criteria(run: Path, *, deliveries: int | None = None) -> dict[str, Any]:
    """Issue 9's learning criteria from a finished run's final evaluation and ``metrics.csv``.

    The initial and final policies are compared on the final evaluation's starts
    (``metrics["final_evaluations"]``: ``initial`` and ``final``), as the run's summary does.
    """
    metrics = _metrics(run)
    ends = metrics["final_evaluations"]
    first, last = ends["initial"], ends["final"]
    start = np.asarray(first["normalised_returns"], dtype=np.float64)  # [W, K]
    end = np.asarray(last["normalised_returns"], dtype=np.float64)
    weights = np.asarray(metrics["summary"]["weights"], dtype=np.float64)  # [W, K]
    k = end.shape[-1]
    deliveries = k - 2 if deliveries is None else deliveries
    favour = weights[:, :deliveries].argmax(0)  # the weight favouring each delivery objective
    delivery_gain = [float(end[favour[i], i] - start[favour[i], i]) for i in range(deliveries)]

    rows = []
    if (run / "metrics.csv").exists():
        with (run / "metrics.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
    tenth = max(1, len(rows) // 10)
    share = None  # MOMAPPO and other methods without a worst objective log no j_max_hist
    if rows and "j_max_hist_0" in rows[0]:
        hist = np.array([[float(r[f"j_max_hist_{i}"]) for i in range(k)] for r in rows[tenth:]])
        share = hist.mean(0) if len(hist) else np.zeros(k)
    spread = end.max(0) - end.min(0)
    critic_points = (  # None: a method without a critic front
        _distinct(last["critic_front"], metrics["summary"]["bounds"])
        if "critic_front" in last
        else None
    )
    checks = {
        "deliveries improve at their favouring weight": all(g > 0 for g in delivery_gain),
        "collision improves": bool(end[:, COLLISION].mean() > start[:, COLLISION].mean()),
        "no objective holds j_max > 60% after the first tenth": (
            None if share is None else bool(share.max() <= 0.6)
        ),
        "critic front has >= 5 points after k-means": (
            None if critic_points is None else critic_points >= 5
        ),
        "spread >= 0.2 on at least half of the objectives": int((spread >= 0.2).sum()) >= k / 2,
    }
    return {
        "run": str(run),
        "frames": last["frames"],
        "episodes": last.get("episodes"),
        "checks": checks,
        "held": sum(bool(v) for v in checks.values()),
        "delivery_gain_at_favouring_weight": delivery_gain,
        "normalised_mean_initial": start.mean(0).tolist(),
        "normalised_mean_final": end.mean(0).tolist(),
        "collision_initial_final": [
            float(start[:, COLLISION].mean()),
            float(end[:, COLLISION].mean()),
        ],
        "j_max_share_after_first_tenth": None if share is None else share.tolist(),
        "critic_front_points": critic_points,
        "spread_final": spread.tolist(),
        "expected_utility": [
            first["metrics"]["expected_utility"],
            last["metrics"]["expected_utility"],
        ],
        "hypervolume": [first["metrics"]["hypervolume"], last["metrics"]["hypervolume"]],
    }


def _distinct(front: list[list[float]], bounds: dict[str, Any]) -> int:
    """Points of the critic front at least ``FRONT_RESOLUTION`` of random-to-best apart.

    The run's evaluator applies the same resolution; this recount also reads runs written
    before it did (k-means then split 1e-6 of critic noise into 20 "points").
    """
    from cimorl.training.evaluator import FRONT_RESOLUTION

    span = np.asarray(bounds["high_discounted"]) - np.asarray(bounds["low_discounted"])
    cells = np.floor(np.asarray(front, dtype=np.float64) / (FRONT_RESOLUTION * span))
    return int(np.unique(cells, axis=0).shape[0])


def _safety(names: list[str]) -> tuple[int, int]:
    """The indices of collision and connectivity among the objective ``names``."""
    missing = [s for s in SAFETY if s not in names]
    if missing:
        raise ValueError(
            f"the study's targets need the resource scenario's objectives {list(SAFETY)}, the "
            f"run's objectives are {names} (missing {missing})"
        )
    return names.index("collision"), names.index("connectivity")


def random_level(bounds: dict[str, Any]) -> np.ndarray:
    """The uniform-random policy's normalised return ``[K]`` on the bounds' starts.

    ``bounds["low"]`` *is* its return (0), except where it already reaches the upper bound
    (``sources`` say "reached at random": ``low = high - 1``, so its return scores 1).
    """
    sources = bounds.get("sources") or [""] * len(bounds["low"])
    return np.asarray([1.0 if "reached at random" in s else 0.0 for s in sources])


def _level(
    level: np.ndarray, weights: np.ndarray, rho: float, ref_point: Any, safety: tuple[int, int]
) -> dict[str, Any]:
    """A policy that ignores the weights (one point ``level [K]``) in the table's terms."""
    from cimorl.metrics import hypervolume
    from cimorl.training.report import conditioned_utility

    eu = conditioned_utility(np.tile(level, (weights.shape[0], 1)), weights, rho)
    return {
        "at_favouring_weight": level.tolist(),
        "collision_min": float(level[safety[0]]),
        "connectivity_min": float(level[safety[1]]),
        "expected_utility": eu,  # one point: the front's and the conditioned EU coincide
        "expected_utility_conditioned": eu,
        "hypervolume": hypervolume(level[None], ref_point),
    }


def run_summary(run: Path) -> dict[str, Any]:
    """The study's numbers of one finished run, all on its final evaluation's starts.

    The policy's at the weight favouring each objective, collision and connectivity at their worst
    weight, both EUs, HV, critic-front points and objectives above the script; the same for the
    scripted controller and the random policy (``scripted``, ``random``) on those starts.
    """
    metrics = _metrics(run)
    summary = metrics["summary"]
    final = metrics["final_evaluations"]["final"]
    names = list(summary["objectives"])
    safety = _safety(names)
    versus = summary.get("vs_scripted")
    if versus is None:
        raise ValueError(f"{run / 'metrics.json'} has no vs_scripted: its scenario has no script")
    returns = np.asarray(final["normalised_returns"], dtype=np.float64)  # [W, K]
    weights = np.asarray(summary["weights"], dtype=np.float64)  # [W, K]
    rho = float(final["metrics"]["rho"])
    scripted = _level(
        np.asarray(versus["scripted_normalised"]), weights, rho, summary["ref_point"], safety
    )
    scripted["expected_utility"] = scripted["expected_utility_conditioned"] = versus[
        "scripted_expected_utility"
    ]
    scripted["hypervolume"] = versus["scripted_hypervolume"]
    minutes = None
    if (run / "metrics.csv").exists():
        with (run / "metrics.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
        if rows and rows[-1].get("time_s"):
            minutes = float(rows[-1]["time_s"]) / 60
    return {
        "run": str(run),
        "seed": summary["seed"],
        "frames": summary["frames"],
        "episodes": summary["final_eval_episodes"],
        "objectives": names,
        "at_favouring_weight": list(versus["at_favouring_weight"]),
        "collision_min": float(returns[:, safety[0]].min()),
        "connectivity_min": float(returns[:, safety[1]].min()),
        "expected_utility": summary["final"]["expected_utility"],
        "expected_utility_conditioned": summary["final"]["expected_utility_conditioned"],
        "hypervolume": summary["final"]["hypervolume"],
        "critic_front_points": (
            _distinct(final["critic_front"], summary["bounds"]) if "critic_front" in final else None
        ),
        "objectives_above_scripted": versus["objectives_above"],
        "initial": summary["initial"],
        "minutes": minutes,
        "scripted": scripted,
        "random": _level(
            random_level(summary["bounds"]), weights, rho, summary["ref_point"], safety
        ),
    }


def targets(summary: dict[str, Any]) -> dict[str, tuple[bool, float, float]]:
    """The study's targets on a :func:`run_summary` (or a config's mean of them).

    ``{name: (held, measured, wanted)}``: at the weight favouring each delivery objective the
    return >= the script's; collision >= the script's - 0.1 and connectivity >= 0.9 at every
    weight; both EUs > the script's; HV > 0 and >= 2x the script's point; >= 5 critic points.
    """
    names = summary["objectives"]
    safety = _safety(names)
    script = summary["scripted"]
    out: dict[str, tuple[bool, float, float]] = {}
    for i, name in enumerate(names):
        if i in safety:
            continue
        got, want = (
            float(summary["at_favouring_weight"][i]),
            float(script["at_favouring_weight"][i]),
        )
        out[f"{name} at its weight >= scripted"] = (got >= want, got, want)
    got, want = float(summary["collision_min"]), float(script["collision_min"]) - 0.1
    out["collision >= scripted - 0.1 at every weight"] = (got >= want, got, want)
    got = float(summary["connectivity_min"])
    out["connectivity >= 0.9 at every weight"] = (got >= 0.9, got, 0.9)
    for key, label in (
        ("expected_utility", "EU over the front > scripted"),
        ("expected_utility_conditioned", "EU of the conditioned policy > scripted"),
    ):
        got, want = float(summary[key]), float(script[key])
        out[label] = (got > want, got, want)
    got, want = float(summary["hypervolume"]), 2.0 * float(script["hypervolume"])
    out["HV > 0 and >= 2x the scripted point's"] = (got > 0 and got >= want, got, want)
    points = summary["critic_front_points"]
    got = float("nan") if points is None else float(points)
    out["critic front >= 5 points"] = (points is not None and got >= 5, got, 5.0)
    return out


def format_targets(checks: dict[str, tuple[bool, float, float]]) -> str:
    """The targets as ``[held]`` / ``[missed]`` lines, each with the measured and wanted value."""
    lines = []
    for name, (held, got, want) in checks.items():
        mark = "held  " if held else "missed"
        lines.append(f"  [{mark}] {name}: {got:.4g} (wanted {want:.4g}, {got - want:+.3g})")
    lines.append(f"  targets held: {sum(h for h, _, _ in checks.values())} of {len(checks)}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- over seeds
def interval(values: list[float]) -> tuple[float, float | None]:
    """Mean and half-width of the 95 % t-interval over ``values`` (``None`` for one value)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("interval needs at least one value")
    if x.size == 1:
        return float(x[0]), None
    from scipy.special import stdtrit  # Student's t quantile (scipy.stats imports 5x slower)

    half = float(stdtrit(x.size - 1, 0.975) * x.std(ddof=1) / math.sqrt(x.size))
    return float(x.mean()), half


#: the per-run numbers averaged over seeds (and the scripted / random rows')
_SCALARS = (
    "collision_min",
    "connectivity_min",
    "expected_utility",
    "expected_utility_conditioned",
    "hypervolume",
    "critic_front_points",
    "objectives_above_scripted",
    "minutes",
    "frames",
)


def aggregate(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Seeds of one config: ``mean`` (a run summary of the means) and ``interval`` per number."""
    first = runs[0]
    k = len(first["objectives"])
    stats: dict[str, Any] = {
        "at_favouring_weight": [
            interval([r["at_favouring_weight"][i] for r in runs]) for i in range(k)
        ]
    }
    for key in _SCALARS:
        values = [r[key] for r in runs if r.get(key) is not None]
        stats[key] = interval(values) if values else None
    mean = {
        "objectives": first["objectives"],
        "at_favouring_weight": [m for m, _ in stats["at_favouring_weight"]],
        **{key: None if stats[key] is None else stats[key][0] for key in _SCALARS},
    }
    for ref in ("scripted", "random"):  # the same starts for every seed: means of equal rows
        mean[ref] = {
            key: np.mean([r[ref][key] for r in runs], axis=0).tolist() for key in first[ref]
        }
    return {
        "runs": len(runs),
        "seeds": [r["seed"] for r in runs],
        "episodes": sorted({r["episodes"] for r in runs}),
        "mean": mean,
        "interval": stats,
    }


def _cell(stat: tuple[float, float | None] | None) -> str:
    if stat is None:
        return "—"
    mean, half = stat
    return f"{mean:.3g}" if half is None else f"{mean:.3g} ± {half:.2g}"


def study_table(configs: dict[str, dict[str, Any]]) -> str:
    """The study as a Markdown table: one row per config, then the scripted and random rows."""
    first = next(iter(configs.values()))
    names = first["mean"]["objectives"]
    head = [
        "config",
        "seeds",
        "frames",
        *[f"{n} at its weight" for n in names],
        "collision, worst weight",
        "connectivity, worst weight",
        "EU over the front",
        "EU conditioned",
        "HV",
        "critic front points",
        "objectives above scripted",
        "train min",
    ]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for name, agg in configs.items():
        s = agg["interval"]
        cells = [name, str(agg["runs"]), f"{s['frames'][0]:.0f}"]
        cells += [_cell(v) for v in s["at_favouring_weight"]]
        cells += [_cell(s[key]) for key in _SCALARS[:-2]]
        cells.append(_cell(s["minutes"]))
        lines.append("| " + " | ".join(cells) + " |")
    for ref in ("scripted", "random"):
        levels = {name: agg["mean"][ref] for name, agg in configs.items()}
        distinct = {json.dumps(v, sort_keys=True) for v in levels.values()}
        for name, level in levels.items():  # one row unless the configs' starts differ
            label = ref if len(distinct) == 1 else f"{ref} ({name})"
            cells = [f"*{label}*", "", ""]
            cells += [f"{v:.3g}" for v in level["at_favouring_weight"]]
            cells += [f"{level[key]:.3g}" for key in _SCALARS[:5]]
            cells += ["—", "—", ""]
            lines.append("| " + " | ".join(cells) + " |")
            if len(distinct) == 1:
                break
    return "\n".join(lines)


def targets_table(configs: dict[str, dict[str, Any]]) -> str:
    """The targets of each config's means over seeds as a Markdown table, held or missed by how much."""
    checks = {name: targets(agg["mean"]) for name, agg in configs.items()}
    head = ["target", *checks]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---|" * len(checks)]
    for target in next(iter(checks.values())):
        cells = [target]
        for c in checks.values():
            held, got, want = c[target]
            cells.append(f"{'held' if held else 'missed'} {got:.3g} ({got - want:+.2g})")
        lines.append("| " + " | ".join(cells) + " |")
    counts = [f"{sum(h for h, _, _ in c.values())} of {len(c)}" for c in checks.values()]
    lines.append("| **held** | " + " | ".join(counts) + " |")
    return "\n".join(lines)


def curves(run: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A run's curves: frames ``[E]``, each objective at its favouring weight ``[E, K]``, script.

    From the evaluations during training (``experiment.eval_episodes`` starts, normalised with
    ``bounds.json``, whose ``scripted_normalised`` is the script's level on those starts).
    """
    metrics = json.loads((run / "metrics.json").read_text())
    weights = np.asarray(metrics["summary"]["weights"], dtype=np.float64)  # [W, K]
    k = weights.shape[1]
    favour = weights.argmax(0)  # [K]
    evaluations = metrics["evaluations"]
    frames = np.asarray([e["frames"] for e in evaluations], dtype=np.float64)
    values = np.asarray(
        [np.asarray(e["normalised_returns"])[favour, np.arange(k)] for e in evaluations]
    )
    bounds = run / "bounds.json"
    script = None
    if bounds.exists():
        level = json.loads(bounds.read_text()).get("scripted_normalised")
        script = None if level is None else np.asarray(level, dtype=np.float64)
    return frames, values, script


def plot_curves(out: Path, study: dict[str, list[Path]], names: list[str]) -> Path:
    """``out``: per objective, its mean over seeds at its favouring weight against frames, per config."""
    from matplotlib.figure import Figure

    k = len(names)
    cols = math.ceil(k / 2)
    fig = Figure(figsize=(4.2 * cols, 6.4))
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.08, top=0.9, hspace=0.38, wspace=0.3)
    axes = np.asarray(fig.subplots(2, cols, squeeze=False)).reshape(-1)
    scripts: list[np.ndarray] = []
    for c, (config, runs) in enumerate(study.items()):
        per_seed = [curves(r) for r in runs]
        shared = sorted(set.intersection(*(set(f.tolist()) for f, _, _ in per_seed)))
        if not shared:
            continue
        mean = np.mean([v[np.isin(f, shared)] for f, v, _ in per_seed], axis=0)  # [E, K]
        for i in range(k):
            axes[i].plot(shared, mean[:, i], color=f"C{c}", label=config)
        for _, _, s in per_seed:
            if s is not None and not any(np.allclose(s, t) for t in scripts):
                scripts.append(s)
    for s in scripts:
        for i in range(k):
            axes[i].axhline(s[i], color="0.3", linestyle="--", linewidth=1, label="scripted")
    for i, ax in enumerate(axes):
        if i >= k:
            ax.set_visible(False)
            continue
        ax.set_title(f"{names[i]}, at its weight")
        ax.set_xlabel("frames")
        if i % cols == 0:
            ax.set_ylabel("normalised return")
    handles, labels = axes[0].get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=True))
    axes[0].legend(unique.values(), unique.keys(), fontsize=8)
    fig.suptitle("objective at its favouring weight (mean over seeds; 0 random, 1 upper bound)")
    fig.savefig(out, dpi=110)
    return out


def summarise_study(
    out: Path, study: dict[str, list[str]], seeds: list[int], exclude: frozenset[str] = frozenset()
) -> dict[str, dict[str, Any]]:
    """The finished runs of each config, aggregated over seeds (configs with none left out).

    ``exclude``: ``config/seed<k>`` labels not to read (jobs refused for other overrides).
    """
    configs = {}
    for name in study:
        runs = [
            out / name / f"seed{s}"
            for s in seeds
            if finished(out / name / f"seed{s}") and f"{name}/seed{s}" not in exclude
        ]
        if runs:
            configs[name] = {**aggregate([run_summary(r) for r in runs]), "dirs": runs}
    return configs


def write_study(out: Path, configs: dict[str, dict[str, Any]]) -> str:
    """``OUT/study.md`` and ``OUT/curves.png``; the Markdown (also printed)."""
    first = next(iter(configs.values()))
    starts = {n: a["episodes"] for n, a in configs.items()}
    if len({json.dumps(e) for e in starts.values()}) == 1:
        episodes = "/".join(map(str, first["episodes"]))
    else:  # configs evaluated on other numbers of starts: not one comparison
        episodes = ", ".join(f"{n}: {'/'.join(map(str, e))}" for n, e in starts.items())
    text = "\n".join(
        [
            f"# Quality study: {', '.join(configs)}",
            "",
            f"Final evaluation ({episodes} starts per weight), normalised returns (0 random, 1 "
            "upper bound); mean ± 95 % t-interval over seeds (one seed: its value). An objective "
            "column is its return at the evaluation weight favouring it; *scripted* and *random* "
            "are those policies on the same starts.",
            "",
            study_table(configs),
            "",
            "## Targets (means over seeds)",
            "",
            targets_table(configs),
            "",
            "![curves](curves.png)",
            "",
        ]
    )
    (out / "study.md").write_text(text)
    plot_curves(
        out / "curves.png", {n: a["dirs"] for n, a in configs.items()}, first["mean"]["objectives"]
    )
    return text


# ---------------------------------------------------------------------------- one run's report
def sampled(run: Path) -> dict[str, Any]:
    """The final checkpoint evaluated with sampled actions (``cimorl-eval actions=sample``)."""
    from cimorl.training import evaluate_checkpoint

    cached = run / "eval_sample" / "metrics.json"
    if cached.exists():
        r = json.loads(cached.read_text())
    else:
        r = evaluate_checkpoint(run / "checkpoint.pt", run / "eval_sample", eval_actions="sample")
    n = np.asarray(r["normalised_returns"], dtype=np.float64)
    return {
        "normalised_mean": n.mean(0).tolist(),
        "spread": (n.max(0) - n.min(0)).tolist(),
        "expected_utility": r["rollouts"]["expected_utility"],
        "hypervolume": r["rollouts"]["hypervolume"],
    }


def report(result: dict[str, Any]) -> str:
    """The criteria as a short table, then the figures behind them (and the targets, if read)."""
    lines = [
        f"quality of {result['run']} after {result['frames']} frames "
        f"(final evaluation, {result.get('episodes')} starts per weight):"
    ]
    applicable = [held for held in result["checks"].values() if held is not None]
    for name, held in result["checks"].items():
        mark = "-" if held is None else "x" if held else " "
        lines.append(f"  [{mark}] {name}" + (" (not applicable)" if held is None else ""))
    lines.append(f"  held: {result['held']} of {len(applicable)}")

    def fmt(values: list[float]) -> str:
        return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"

    for key in (
        "delivery_gain_at_favouring_weight",
        "normalised_mean_initial",
        "normalised_mean_final",
        "j_max_share_after_first_tenth",
        "spread_final",
        "expected_utility",
        "hypervolume",
    ):
        value = result[key]
        lines.append(f"  {key}: {'n/a' if value is None else fmt(value)}")
    lines.append(f"  critic_front_points: {result['critic_front_points']}")
    if "sampled" in result:
        lines.append("  final checkpoint with sampled actions (seeded):")
        for key, value in result["sampled"].items():
            lines.append(f"    {key}: {fmt(value) if isinstance(value, list) else f'{value:.3g}'}")
    if "targets" in result:
        lines.append("  targets against the scripted controller:")
        lines.append(format_targets({k: tuple(v) for k, v in result["targets"].items()}))
    return "\n".join(lines)


def read_run(run: Path, *, sample: bool = False) -> dict[str, Any]:
    """One finished run: its criteria, its targets (where it has a script), ``quality.json``."""
    result = criteria(run)
    try:
        result["targets"] = targets(run_summary(run))
    except ValueError as err:  # another scenario, or no script: the criteria alone
        result["targets_not_applicable"] = str(err)
    if sample:
        result["sampled"] = sampled(run)
    (run / "quality.json").write_text(json.dumps(result, indent=2))
    return result


def record_study(out: Path, study: dict[str, list[str]], seeds: list[int]) -> None:
    """Add ``study``'s configs and ``seeds`` to ``OUT/study.json`` (what ``--read OUT`` reads).

    Several processes may share one OUT, each with its own configs: the record keeps them all.
    """
    saved = out / "study.json"
    data = json.loads(saved.read_text()) if saved.exists() else {"configs": {}, "seeds": []}
    data["configs"].update(study)
    data["seeds"] = sorted({*data["seeds"], *seeds})
    out.mkdir(parents=True, exist_ok=True)
    saved.write_text(json.dumps(data, indent=2))


def _recorded_study(out: Path) -> tuple[dict[str, list[str]], list[int]]:
    """The configs and seeds of the study under ``out`` (its ``study.json``, else its folders)."""
    saved = out / "study.json"
    if saved.exists():
        data = json.loads(saved.read_text())
        return data["configs"], data["seeds"]
    configs = sorted(p.parent.parent.name for p in out.glob("*/seed*/metrics.json"))
    seeds = sorted(
        {int(p.parent.name.removeprefix("seed")) for p in out.glob("*/seed*/metrics.json")}
    )
    return {name: [] for name in configs}, seeds


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--study",
        nargs="+",
        action="append",
        metavar="NAME=OVERRIDES",
        help="a named config (NAME=override override ...) or a YAML/JSON file of them; repeatable",
    )
    parser.add_argument("--seeds", type=int, nargs="+", help="training seeds (default: 0)")
    parser.add_argument(
        "--frames", type=int, help="experiment.total_frames (default: the config's)"
    )
    parser.add_argument(
        "--eval-every", type=int, help="experiment.eval_every (default: the config's)"
    )
    parser.add_argument("--out", type=Path, default=Path("outputs/quality"))
    parser.add_argument("--threads", type=int, help="experiment.threads (default: the config's)")
    parser.add_argument("--jobs", type=int, default=1, help="jobs at once, each in its own process")
    parser.add_argument("--read", type=Path, help="only read: a study's OUT, or one run directory")
    parser.add_argument(
        "--sample", action="store_true", help="also evaluate each final policy with sampled actions"
    )
    parser.add_argument("--job", type=Path, help=argparse.SUPPRESS)  # one job, for --jobs N
    parser.add_argument("--job-config", default="", help=argparse.SUPPRESS)
    parser.add_argument("--job-seed", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("overrides", nargs="*", help="cimorl-train overrides of every config")
    args = parser.parse_args(argv)
    if args.job is not None:
        status = run_job(Job(args.job_config, args.job_seed, args.job, tuple(args.overrides)))
        print(f"[study] {args.job_config}/seed{args.job_seed}: {status}")
        return {"status": status}
    if args.read is not None and (args.read / "metrics.json").exists():
        try:
            result = read_run(args.read, sample=args.sample)
        except ValueError as err:  # a run that did not finish, or predates its final evaluation
            parser.error(str(err))
        print(report(result))
        return result

    out = args.read or args.out
    try:
        study = parse_study(args.study)
    except ValueError as err:
        parser.error(str(err))
    seeds = args.seeds or [0]
    if args.read is not None:  # what the study under OUT ran, unless named here
        recorded, found = _recorded_study(out)
        study = study if args.study else recorded
        seeds = args.seeds or found or seeds
    statuses: dict[str, str] = {}
    failures: dict[str, str] = {}
    if args.read is None:
        base = [] if args.threads is None else [f"experiment.threads={args.threads}"]
        base += [] if args.frames is None else [f"experiment.total_frames={args.frames}"]
        base += [] if args.eval_every is None else [f"experiment.eval_every={args.eval_every}"]
        jobs = study_jobs(out, study, seeds, merge_overrides(base, args.overrides))
        out.mkdir(parents=True, exist_ok=True)
        refused = {j.config for j in jobs if _refused(j)}  # kept out of the record
        record_study(out, {n: o for n, o in study.items() if n not in refused}, seeds)
        statuses, failures = run_jobs(jobs, args.jobs)
    configs = summarise_study(out, study, seeds, frozenset(failures))
    for name, agg in configs.items():
        for run in agg["dirs"]:
            result = read_run(run, sample=args.sample)
            checks = [v for v in result["checks"].values() if v is not None]
            done = [h for h, _, _ in result.get("targets", {}).values()]
            label = f"{name}/{run.name}"
            print(
                f"[study] {label} ({statuses.get(label, 'read')}): criteria held {sum(checks)} of "
                f"{len(checks)}, targets held {sum(done)} of {len(done)}"
            )
    if failures:
        print("[study] failed jobs (rerun to retry):", file=sys.stderr)
        for label, why in failures.items():
            print(f"  {label}: {why}", file=sys.stderr)
    if not configs:
        print(f"no finished runs under {out}")
        return {"configs": {}, "jobs": statuses, "failed": failures}
    print(write_study(out, configs))
    return {
        "configs": {
            name: {
                "runs": agg["runs"],
                "seeds": agg["seeds"],
                "mean": agg["mean"],
                "targets": targets(agg["mean"]),
            }
            for name, agg in configs.items()
        },
        "jobs": statuses,
        "failed": failures,
    }


if __name__ == "__main__":
    from cimorl.errors import Interrupted

    try:
        outcome = main()
    except Interrupted as stop:  # Ctrl-C or SIGTERM: the job saved its checkpoint
        print(f"[study] {stop}; the same command resumes the study", file=sys.stderr)
        sys.exit(128 + stop.signum)
    sys.exit(1 if outcome.get("failed") else 0)
