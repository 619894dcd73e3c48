"""The env demo (README's main job until the training app exists) runs and draws an episode."""

from __future__ import annotations

from cimorl.apps.env_demo import run


def test_demo_writes_png_and_greedy_agents_deliver(tmp_path):
    out = run(["--out", str(tmp_path), "--num-envs", "8", "--steps", "3", "--seed", "0"])
    png = tmp_path / "episode.png"
    assert png.exists() and png.stat().st_size > 10_000
    assert out["steps"] == 250
    assert out["units_delivered"] > 0  # the heuristic really delivers
    assert out["agent_steps_per_s"] > 0
