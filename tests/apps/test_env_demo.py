"""The env demo (README's main job until the training app exists) runs and draws an episode."""

from __future__ import annotations

import cimorl.plots
from cimorl.apps.env_demo import run
from cimorl.envs.resource import ResourceAssignmentScenario


def test_demo_writes_png_and_greedy_agents_deliver(tmp_path, monkeypatch):
    drawn = []
    real = cimorl.plots.plot_trajectories

    def spy(positions, path, regions=None, **kwargs):
        drawn.append((positions, regions, kwargs))
        return real(positions, path, regions, **kwargs)

    monkeypatch.setattr(cimorl.plots, "plot_trajectories", spy)  # the library draws the episode
    out = run(["--out", str(tmp_path), "--num-envs", "8", "--steps", "3", "--seed", "0"])
    png = tmp_path / "episode.png"
    assert out["png"] == str(png)
    assert png.exists() and png.stat().st_size > 10_000
    assert out["steps"] == 250
    assert out["units_delivered"] > 0  # the heuristic really delivers
    assert out["agent_steps_per_s"] > 0
    # the scenario's own objective names (consumers counted from 1), one per return
    names = list(ResourceAssignmentScenario().objective_names)
    assert out["objectives"] == names and names[0] == "consumer 1"
    assert len(out["return"]) == len(names)
    # ... and its own regions, labelled with the same names
    ((positions, regions, kwargs),) = drawn
    assert positions.shape[0] == out["steps"] + 1
    assert [r["label"] for r in regions] == names[:-2]
    assert {r["kind"] for r in regions} == {"consumer"}
    assert "seed 0" in kwargs["title"]
