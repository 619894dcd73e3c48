"""Tests of cimorl.plots: every plot writes a PNG, and what a reader needs is in it.

Each figure is inspected through ``return_figure=True``: legend entries, panel titles, labels
written in place, axis limits, and that no two texts overlap nor leave the figure.
"""

from __future__ import annotations

import doctest
from pathlib import Path

import numpy as np
import pytest
import torch

import cimorl.plots as plots
from cimorl.plots import (
    plot_front,
    plot_learning_curves,
    plot_normalised_returns,
    plot_trajectories,
    plot_weight_trajectories,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _is_png(path: Path) -> bool:
    data = path.read_bytes()
    return len(data) > 1000 and data.startswith(PNG_MAGIC)


def _image_size(path: Path) -> tuple[int, int]:
    """Width and height from the PNG header (IHDR)."""
    data = path.read_bytes()
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def _texts(fig) -> list:
    """Every visible, non-empty text of ``fig``: tick labels, axis labels, titles, legends."""
    out = []
    for ax in fig.axes:
        if not ax.get_visible() or not ax.axison:
            continue
        for labels, (low, high), coord in (
            (ax.get_xticklabels(), sorted(ax.get_xlim()), 0),
            (ax.get_yticklabels(), sorted(ax.get_ylim()), 1),
        ):  # the locator's ticks outside the view are not drawn
            out += [t for t in labels if low - 1e-9 <= t.get_position()[coord] <= high + 1e-9]
        out += [ax.xaxis.label, ax.yaxis.label, ax.title]
    for legend in _legends(fig):
        out += [*legend.get_texts(), legend.get_title()]
    out += fig.texts  # the suptitle
    return [t for t in out if t.get_visible() and t.get_text().strip()]


def _overlaps(fig) -> list[tuple[str, str]]:
    """Pairs of texts of ``fig`` whose boxes intersect (after drawing)."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    texts = _texts(fig)
    boxes = [t.get_window_extent(renderer) for t in texts]
    return [
        (texts[i].get_text(), texts[j].get_text())
        for i in range(len(texts))
        for j in range(i + 1, len(texts))
        if boxes[i].overlaps(boxes[j])
    ]


def _outside(fig) -> list[str]:
    """Texts of ``fig`` that reach beyond the figure (cut off in the PNG)."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    box = fig.bbox
    out = []
    for t in _texts(fig):
        e = t.get_window_extent(renderer)
        if e.x0 < box.x0 - 0.5 or e.y0 < box.y0 - 0.5 or e.x1 > box.x1 + 0.5 or e.y1 > box.y1 + 0.5:
            out.append(t.get_text())
    return out


def _legends(fig) -> list:
    """The figure's legends, then those of its axes."""
    return [*fig.legends, *(ax.get_legend() for ax in fig.axes if ax.get_legend() is not None)]


def _legend_texts(fig) -> list[str]:
    return [t.get_text() for legend in _legends(fig) for t in legend.get_texts()]


RESOURCE_NAMES = [
    "consumer 1",
    "consumer 2",
    "consumer 3",
    "consumer 4",
    "collision",
    "connectivity",
]


@pytest.mark.parametrize("module", [plots.curves, plots.episodes, plots.fronts])
def test_doctests(module):
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


@pytest.mark.parametrize("k", [2, 4])
def test_plot_front_writes_png(tmp_path, k):
    rng = np.random.default_rng(k)
    front = rng.random((20, k))
    out = plot_front(front, tmp_path / "sub" / "front.png")  # parent folders are created
    assert out == tmp_path / "sub" / "front.png" and _is_png(out)
    names = [f"J{i}" for i in range(k)]
    both = plot_front(
        [front, torch.from_numpy(rng.random((7, k)))],
        str(tmp_path / "both.png"),
        labels=["critic", "rollouts"],
        objective_names=names,
        title="fronts",
    )
    assert isinstance(both, Path) and _is_png(both)
    mapping = plot_front({"critic": front, "rollouts": front * 0.9}, tmp_path / "map.png")
    assert _is_png(mapping)


def test_plot_front_grid_grows_with_k(tmp_path):
    small = plot_front(np.random.default_rng(0).random((5, 2)), tmp_path / "k2.png")
    large = plot_front(np.random.default_rng(0).random((5, 4)), tmp_path / "k4.png")
    assert _image_size(large)[0] > _image_size(small)[0]  # a 3 x 3 grid of projections


@pytest.mark.parametrize("k", [2, 3])
def test_plot_front_legend_clear_of_the_title(tmp_path, k):
    rng = np.random.default_rng(k)
    fronts = {
        "critic V_φ over w*, k-means": rng.random((20, k)),
        "rollouts, discounted": rng.random((20, k)),
    }
    title = "cimorl on attack_defend: discounted (γ=0.99), normalised"
    out, fig = plot_front(fronts, tmp_path / "f.png", title=title, return_figure=True)
    assert _is_png(out)
    assert [t.replace("\n", " ") for t in _legend_texts(fig)] == list(fronts)
    assert _overlaps(fig) == [] and _outside(fig) == []


def test_plot_front_k6_outer_labels_only_and_legend(tmp_path):
    rng = np.random.default_rng(6)
    fronts = {"initial (rollouts)": rng.random((30, 6)), "final (rollouts)": rng.random((30, 6))}
    out, fig = plot_front(
        fronts,
        tmp_path / "k6.png",
        objective_names=RESOURCE_NAMES,
        title="resource",
        return_figure=True,
    )
    assert _is_png(out)
    assert _legend_texts(fig) == ["initial (rollouts)", "final (rollouts)"]
    axes = np.asarray(fig.axes).reshape(5, 5)
    assert [axes[4, c].get_xlabel() for c in range(5)] == RESOURCE_NAMES[:5]
    assert [axes[r, 0].get_ylabel() for r in range(5)] == RESOURCE_NAMES[1:]
    for r in range(5):
        for c in range(r + 1):
            inner_x = [t.get_text() for t in axes[r, c].get_xticklabels() if t.get_visible()]
            inner_y = [t.get_text() for t in axes[r, c].get_yticklabels() if t.get_visible()]
            assert (r == 4) == any(inner_x) and (c == 0) == any(inner_y), (r, c)
            assert (r == 4) == bool(axes[r, c].get_xlabel())
    assert _overlaps(fig) == [] and _outside(fig) == []


def test_plot_front_errors(tmp_path):
    with pytest.raises(ValueError, match="K >= 2"):
        plot_front(np.ones((3, 1)), tmp_path / "x.png")
    with pytest.raises(ValueError, match="labels must name each of the 1"):
        plot_front(np.ones((3, 2)), tmp_path / "x.png", labels=["a", "b"])
    with pytest.raises(ValueError, match="objective_names must have 2 entries"):
        plot_front(np.ones((3, 2)), tmp_path / "x.png", objective_names=["a"])
    with pytest.raises(ValueError, match="same K"):
        plot_front([np.ones((3, 2)), np.ones((3, 3))], tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_plot_learning_curves(tmp_path):
    steps = np.arange(10) * 2000
    rng = np.random.default_rng(0)
    history = {
        "hypervolume": rng.random((3, 10)).cumsum(1),  # [runs, T]: mean and std band
        "expected_utility": rng.random(10).tolist(),
        "sparsity": torch.rand(10),
        "diversity": rng.random(10),
    }
    assert _is_png(plot_learning_curves(history, steps, tmp_path / "curves.png"))
    labels = {"hypervolume": "hypervolume (normalised)", "sparsity": "sparsity (lower is better)"}
    out, fig = plot_learning_curves(
        history, steps, tmp_path / "labelled.png", labels=labels, return_figure=True
    )
    assert _is_png(out)
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == [
        "hypervolume (normalised)",
        "expected_utility",
        "sparsity (lower is better)",
        "diversity",
    ]
    with pytest.raises(
        ValueError, match=r"labels name metrics that are not in history: \['nope'\]"
    ):
        plot_learning_curves(history, steps, tmp_path / "bad.png", labels={"nope": "x"})
    with pytest.raises(ValueError, match=r"history\['x'\] must have shape \[T=10\]"):
        plot_learning_curves({"x": [1.0, 2.0]}, steps, tmp_path / "bad.png")
    with pytest.raises(ValueError, match="at least one metric"):
        plot_learning_curves({}, steps, tmp_path / "bad.png")


@pytest.mark.parametrize("k", [2, 4])
def test_plot_normalised_returns(tmp_path, k):
    rng = np.random.default_rng(k)
    runs = {
        "CIMORL N=5": rng.random((10, k)) + 1.0,
        "CIMORL-TS N=5": torch.rand(10, k) + 1.5,
        "MOMAPPO N=5": rng.random((10, k)),
    }
    out = plot_normalised_returns(runs, tmp_path / "returns.png", title="team size")
    assert _is_png(out)
    with pytest.raises(ValueError, match="objective_names must have"):
        plot_normalised_returns(runs, tmp_path / "bad.png", objective_names=["a"])


def _errorbar_ends(ax) -> np.ndarray:
    """Lowest and highest y of every error bar of ``ax``."""
    ys = [seg[:, 1] for c in ax.collections for seg in c.get_segments()]
    return np.array([[y.min(), y.max()] for y in ys])


@pytest.mark.parametrize(
    "names",
    [
        RESOURCE_NAMES,
        [
            "consumer delivery north-east",
            "consumer delivery south-west",
            "collision avoidance",
            "network connectivity of the team",
        ],
    ],
)
def test_plot_normalised_returns_ticks_do_not_overlap_and_bars_fit(tmp_path, names):
    k = len(names)
    rng = np.random.default_rng(k)
    runs = {
        "CIMORL": rng.normal(3, 4, (5, k)),
        "MOMAPPO": rng.normal(-2, 6, (5, k)),
        "CIMORL-TS": rng.normal(9, 3, (5, k)),
    }
    bounds = (np.full(k, -10.0), np.full(k, 10.0))
    out, fig = plot_normalised_returns(
        runs, tmp_path / "r.png", names, bounds=bounds, title="team size 5", return_figure=True
    )
    assert _is_png(out)
    ax = fig.axes[0]
    assert [t.get_text().replace("\n", " ") for t in ax.get_xticklabels()] == names
    assert _overlaps(fig) == [] and _outside(fig) == []
    low, high = ax.get_ylim()
    ends = _errorbar_ends(ax)
    assert len(ends) == 3 * k and ends.min() > low and ends.max() < high  # never clipped
    assert low < 0.0 < 1.0 < high
    assert {"random policy", "upper bound"} <= {t.get_text() for t in ax.texts}


def test_plot_normalised_returns_no_spread_is_not_a_perfect_score(tmp_path):
    rng = np.random.default_rng(0)
    runs = {"a": rng.random((4, 3)), "b": rng.random((4, 3))}
    runs["a"][:, 1] = runs["b"][:, 1] = 7.0  # objective 2: every return equal
    out, fig = plot_normalised_returns(runs, tmp_path / "flat.png", return_figure=True)
    assert _is_png(out)
    ax = fig.axes[0]
    from matplotlib.container import BarContainer

    bars = [c for c in ax.containers if isinstance(c, BarContainer)]
    heights = np.array([[bar.get_height() for bar in c] for c in bars])  # [methods, K]
    assert np.allclose(heights[:, 1], 0.5) and (heights[:, [0, 2]] < 1.0 + 1e-9).all()
    assert [bar.get_hatch() for bar in bars[0]] == [None, "///", None]
    assert [t.get_text() for t in ax.texts] == ["no spread"]
    assert "random policy" not in {t.get_text() for t in ax.texts}  # no bounds: no 0/1 marks


@pytest.mark.parametrize("k", [2, 4])
def test_plot_weight_trajectories(tmp_path, k):
    conc = torch.rand(60, 5, k).cumsum(0) + 0.1  # [T, N, K] Dirichlet concentrations
    assert _is_png(plot_weight_trajectories(conc, tmp_path / "conc.png"))
    weights = torch.distributions.Dirichlet(torch.ones(k)).sample((60, 12))  # many agents
    out = plot_weight_trajectories(
        weights, tmp_path / "w.png", objective_names=[f"J{i}" for i in range(k)], steps=range(60)
    )
    assert _is_png(out)
    assert _is_png(plot_weight_trajectories(np.ones((10, k)), tmp_path / "one.png"))  # [T, K]
    with pytest.raises(ValueError, match="positive sum"):
        plot_weight_trajectories(-conc, tmp_path / "bad.png")
    with pytest.raises(ValueError, match=r"steps must have shape \[T=60\]"):
        plot_weight_trajectories(conc, tmp_path / "bad.png", steps=range(5))
    with pytest.raises(ValueError, match=r"groups must have shape \[N=5\]"):
        plot_weight_trajectories(conc, tmp_path / "bad.png", groups=[0, 1])


def _coalitions(t: int = 40, k: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """``[T, 20, K]`` concentrations of 3 coalitions (7, 7, 6 agents) and each agent's one."""
    rng = np.random.default_rng(3)
    coalition = np.repeat(np.arange(3), [7, 7, 6])
    final = rng.dirichlet(np.ones(k), size=3)[coalition] * 30.0  # [N, K]
    alpha = np.linspace(0.0, 1.0, t)[:, None, None]
    return 2.0 * (1 - alpha) + final[None] * alpha + 0.1 * rng.random((t, 20, k)), coalition


def test_plot_weight_trajectories_few_agents_one_line_each(tmp_path):
    conc = torch.rand(30, 4, 3) + 0.1
    out, fig = plot_weight_trajectories(
        conc, tmp_path / "few.png", ["a", "b", "c"], return_figure=True
    )
    assert _is_png(out)
    assert _legend_texts(fig) == ["agent 0", "agent 1", "agent 2", "agent 3"]
    assert all(len(ax.lines) == 4 for ax in fig.axes)
    assert fig.axes[0].get_ylabel().startswith("mean weight")  # concentrations were normalised
    w = torch.distributions.Dirichlet(torch.ones(3)).sample((30, 4))
    _, fig = plot_weight_trajectories(w, tmp_path / "w.png", return_figure=True)
    assert fig.axes[0].get_ylabel() == "weight"  # already on the simplex
    assert np.allclose(fig.axes[0].lines[0].get_ydata(), w[:, 0, 0].numpy())


def test_plot_weight_trajectories_many_agents_by_group(tmp_path):
    conc, coalition = _coalitions()
    out, fig = plot_weight_trajectories(
        conc,
        tmp_path / "teams.png",
        RESOURCE_NAMES,
        groups=coalition + 1,
        group_name="team",
        return_figure=True,
    )
    assert _is_png(out)
    assert _legend_texts(fig) == ["team 1 (7 agents)", "team 2 (7 agents)", "team 3 (6 agents)"]
    assert "median" in fig.legends[0].get_title().get_text()
    for ax in fig.axes:  # one median line and one band per team, not one line per agent
        assert len(ax.lines) == 3 and len(ax.collections) == 3
    assert [ax.get_title() for ax in fig.axes] == RESOURCE_NAMES
    team1 = (conc / conc.sum(-1, keepdims=True))[:, coalition == 0, 0]
    assert np.allclose(fig.axes[0].lines[0].get_ydata(), np.median(team1, axis=1))
    assert _overlaps(fig) == [] and _outside(fig) == []


def test_plot_weight_trajectories_many_agents_kmeans(tmp_path):
    conc, _ = _coalitions()
    out, fig = plot_weight_trajectories(
        conc, tmp_path / "km.png", RESOURCE_NAMES, return_figure=True
    )
    assert _is_png(out)
    assert "k-means on the final weights" in fig.legends[0].get_title().get_text()
    assert _legend_texts(fig) == [
        "coalition 1 (7 agents)",
        "coalition 2 (7 agents)",
        "coalition 3 (6 agents)",
    ]
    _, fig = plot_weight_trajectories(conc, tmp_path / "km2.png", n_clusters=2, return_figure=True)
    assert len(_legend_texts(fig)) == 2


@pytest.mark.parametrize("dim", [2, 3])
def test_plot_trajectories(tmp_path, dim):
    pos = np.cumsum(np.random.default_rng(dim).normal(size=(80, 6, dim)), axis=0) * 0.02
    regions = [
        {"center": [0.2, 0.2], "radius": 0.1, "label": "consumer 1"},
        ([-0.2, 0.1], 0.05),
    ]
    out = plot_trajectories(pos, tmp_path / "traj.png", regions=regions, groups=[0, 0, 0, 1, 1, 1])
    assert _is_png(out)
    assert _is_png(plot_trajectories(torch.from_numpy(pos), tmp_path / "plain.png"))
    with pytest.raises(ValueError, match=r"positions must have shape \[T, N, dim\]"):
        plot_trajectories(pos[..., :1], tmp_path / "bad.png")
    with pytest.raises(ValueError, match=r"groups must have shape \[N=6\]"):
        plot_trajectories(pos, tmp_path / "bad.png", groups=[0, 1])
    with pytest.raises(ValueError, match="radius > 0"):
        plot_trajectories(pos, tmp_path / "bad.png", regions=[([0.0, 0.0], -1.0)])


def test_plot_trajectories_labels_regions_and_agents(tmp_path):
    rng = np.random.default_rng(0)
    pos = np.clip(np.cumsum(rng.normal(size=(50, 5, 2)), axis=0) * 0.02, -1, 1)
    regions = [
        {
            "center": torch.tensor([0.5 * i - 0.7, 0.3]),
            "radius": 0.15,
            "label": f"consumer {i + 1}",
            "kind": "consumer",
        }
        for i in range(4)
    ]
    title = "cimorl on attack_defend: one episode (seed 12345) with a longer tail of words"
    out, fig = plot_trajectories(pos, tmp_path / "t.png", regions, title=title, return_figure=True)
    assert _is_png(out)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.texts] == [f"consumer {i + 1}" for i in range(4)]
    assert [tuple(t.get_position()) for t in ax.texts][1] == pytest.approx((-0.2, 0.3))
    assert _legend_texts(fig) == [
        *(f"agent {i}" for i in range(5)),
        "start",
        "end",
        "consumer region",
        "arena",
    ]
    low_x, high_x = ax.get_xlim()
    low_y, high_y = ax.get_ylim()
    assert low_x <= -1 and high_x >= 1 and low_y <= -1 and high_y >= 1  # the whole box
    assert ax.get_aspect() == 1.0
    assert ax.get_title().replace("\n", " ") == title
    assert _outside(fig) == []
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    assert ax.title.get_window_extent(renderer).width <= fig.bbox.width


def test_plot_trajectories_teams(tmp_path):
    rng = np.random.default_rng(1)
    pos = np.cumsum(rng.normal(size=(30, 20, 3)), axis=0) * 0.01  # 4 teams of 5, 3-D
    teams = torch.arange(4).repeat_interleave(5)
    regions = [
        {
            "center": [np.cos(a), np.sin(a), 0.0],
            "radius": 0.2,
            "label": f"home of team {t}",
            "kind": "home",
            "color": f"C{t}",
        }
        for t, a in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False) * 0.7)
    ]
    out, fig = plot_trajectories(
        pos,
        tmp_path / "teams.png",
        regions,
        groups=teams,
        title="cimorl on attack_defend: one episode (seed 12345)",
        return_figure=True,
    )
    assert _is_png(out)
    # one entry per team (20 agents), markers explained, homes labelled in place (4 colours)
    assert _legend_texts(fig) == [
        *(f"team {t} (5 agents)" for t in range(4)),
        "start",
        "end",
        "arena",
    ]
    assert sorted(t.get_text() for t in fig.axes[0].texts) == [
        f"home of team {t}" for t in range(4)
    ]
    assert _outside(fig) == [] and "\n" not in fig.axes[0].get_title()
    small = plot_trajectories(pos[:, :8], tmp_path / "8.png", groups=teams[:8], return_figure=True)[
        1
    ]
    assert _legend_texts(small)[:2] == ["team 0, agent 0", "team 0, agent 1"]
    assert len(_legend_texts(small)) == 8 + 3
    plain = plot_trajectories(pos, tmp_path / "plain.png", box=None, return_figure=True)[1]
    assert _legend_texts(plain) == ["20 agents, one colour each", "start", "end"]


def test_frame_ticks_are_compact_and_few(tmp_path):
    from cimorl.plots import plot_objective_curves

    rng = np.random.default_rng(0)
    frames = np.linspace(0, 300_000, 16)
    _, fig = plot_objective_curves(
        frames, rng.random((16, 4, 2)), rng.dirichlet(np.ones(2), 4), tmp_path / "o.png",
        return_figure=True,
    )  # fmt: skip
    fig.canvas.draw()
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    assert 2 <= len(labels) <= 6 and all(len(s) <= 5 for s in labels), labels
    assert {"100k", "200k"} <= set(labels), labels
