"""The dashboard's charts, as Plotly figure specifications (plain dicts, JSON-ready).

Every chart is built here, in Python; the page only hands each figure to
``Plotly.react`` (``static/dashboard.js``). Ellipses are layout shapes: the 2-sigma
ellipse of each Gaussian's marginal over the two shown dimensions, an exact affine image
of a circle drawn with four cubic Bezier arcs (Plotly's SVG paths have no arc command),
filled with the colour of its ALP on the Viridis scale, the scale of the ALP colour bar.
The figures are plain dicts rather than ``plotly.graph_objects``: those validate every
property, milliseconds per push, and the service builds a figure for every update.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from plotly.colors import sequential

from teacher_service.dashboard.introspect import Fit, InList
from teacher_service.teachers import GaussianView

__all__ = [
    "ALP_SCALE",
    "RETURN_SCALE",
    "alp_colour",
    "ellipse_path",
    "ellipse_shapes",
    "history_figure",
    "in_list_figure",
    "packed",
    "returns_figure",
    "scores_figure",
    "stages_figure",
    "task_space_figure",
    "unpacked",
]

ALP_SCALE = "Viridis"
RETURN_SCALE = [[0.0, "#3b4cc0"], [0.5, "#dddddd"], [1.0, "#b40426"]]
"""Returns: blue (low) to red (high) through grey, apart from the ALP's Viridis."""
N_STD = 2.0
"""Ellipses are drawn at 2 standard deviations (as ``classroom status --plot``)."""
_KAPPA = 4.0 * (math.sqrt(2.0) - 1.0) / 3.0
"""Control-point distance of a quarter circle drawn as one cubic Bezier curve."""
_MARGIN = dict(l=60, r=20, t=40, b=50)


def _round(values: Any, digits: int = 4) -> list[Any]:
    return np.round(np.asarray(values, dtype=np.float64), digits).tolist()


def packed(values: Any) -> dict[str, str]:
    """A numeric array as Plotly's typed-array spec (float32, base64): what plotly.js
    decodes itself, and a hundred times cheaper to encode than a JSON list of floats."""
    data = np.ascontiguousarray(values, dtype="<f4")
    return {"dtype": "f4", "bdata": base64.b64encode(data.tobytes()).decode("ascii")}


def unpacked(values: Any) -> np.ndarray:
    """The array of a :func:`packed` spec (or of a plain list)."""
    if isinstance(values, dict):
        return np.frombuffer(base64.b64decode(values["bdata"]), dtype="<f4").astype(np.float64)
    return np.asarray(values, dtype=np.float64)


_CIRCLE = np.array(
    [(1, 0)]
    + [
        point
        for (c1, c2, end) in (
            ((1, _KAPPA), (_KAPPA, 1), (0, 1)),
            ((-_KAPPA, 1), (-1, _KAPPA), (-1, 0)),
            ((-1, -_KAPPA), (-_KAPPA, -1), (0, -1)),
            ((_KAPPA, -1), (1, -_KAPPA), (1, 0)),
        )
        for point in (c1, c2, end)
    ],
    dtype=np.float64,
)
"""The unit circle as a start point and four cubic Bezier quarters (3 points each)."""


def ellipse_path(mean: Sequence[float], cov: Any, n_std: float = N_STD) -> str:
    """The SVG path of the ``n_std`` ellipse of a 2-D Gaussian: four Bezier quarters."""
    cov = np.asarray(cov, dtype=np.float64).reshape(2, 2)
    values, vectors = np.linalg.eigh((cov + cov.T) / 2)
    transform = vectors * (n_std * np.sqrt(np.clip(values, 0.0, None)))  # columns: axes
    points = np.asarray(mean, dtype=np.float64).reshape(2) + _CIRCLE @ transform.T
    text = [f"{x:.5g},{y:.5g}" for x, y in points.tolist()]
    quarters = " ".join(f"C {' '.join(text[i : i + 3])}" for i in (1, 4, 7, 10))
    return f"M {text[0]} {quarters} Z"


def _rgb(hex_colour: str) -> np.ndarray:
    return np.array([int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)], dtype=np.float64)


_VIRIDIS = np.array([_rgb(c) for c in sequential.Viridis])
"""Plotly's own Viridis stops (the ALP colour bar's), interpolated linearly as Plotly
does: ``plotly.colors.sample_colorscale`` takes milliseconds per call."""


def alp_colour(alp: float, alp_max: float) -> str:
    """The Viridis colour of ``alp`` on the scale [0, alp_max]."""
    level = 0.0 if not alp_max > 0 else min(max(alp / alp_max, 0.0), 1.0)
    position = level * (len(_VIRIDIS) - 1)
    low = min(int(position), len(_VIRIDIS) - 2)
    r, g, b = _VIRIDIS[low] + (position - low) * (_VIRIDIS[low + 1] - _VIRIDIS[low])
    return f"rgb({round(r)}, {round(g)}, {round(b)})"


def _with_alpha(rgb: str, alpha: float) -> str:
    return rgb.replace("rgb(", "rgba(").replace(")", f", {alpha})")


def ellipse_shapes(
    gaussians: Sequence[GaussianView], pair: tuple[int, int], alp_max: float
) -> list[dict[str, Any]]:
    x, y = pair
    shapes = []
    for g in gaussians:
        mean = (g.mean[x], g.mean[y])
        cov = [[g.covariance[x][x], g.covariance[x][y]], [g.covariance[y][x], g.covariance[y][y]]]
        colour = alp_colour(g.alp, alp_max)
        shapes.append(
            {
                "type": "path",
                "path": ellipse_path(mean, cov),
                "xref": "x",
                "yref": "y",
                "fillcolor": _with_alpha(colour, 0.35),
                "line": {
                    "color": colour,
                    "width": 2,
                    "dash": "dash" if g.source == "in" else "solid",
                },
                "layer": "below",
                "name": f"gaussian-{g.source}",
            }
        )
    return shapes


def _alp_bar(alp_max: float, x: float = 1.02, length: float = 0.45) -> dict[str, Any]:
    """An invisible trace that only draws the ALP colour bar."""
    return {
        "type": "scatter",
        "x": [None],
        "y": [None],
        "mode": "markers",
        "showlegend": False,
        "hoverinfo": "skip",
        "marker": {
            "color": [0.0],
            "cmin": 0.0,
            "cmax": max(alp_max, 1e-9),
            "colorscale": ALP_SCALE,
            "showscale": True,
            "colorbar": {
                "title": {"text": "ALP"},
                "x": x,
                "len": length,
                "y": length / 2 if length < 1 else 0.5,
            },
        },
    }


def _axes(
    names: Sequence[str], low: Sequence[float], high: Sequence[float], pair: tuple[int, int]
) -> dict[str, Any]:
    x, y = pair
    return {
        "xaxis": {"title": {"text": names[x]}, "range": [low[x], high[x]], "zeroline": False},
        "yaxis": {"title": {"text": names[y]}, "range": [low[y], high[y]], "zeroline": False},
    }


def _means_trace(gaussians: Sequence[GaussianView], pair: tuple[int, int]) -> dict[str, Any]:
    x, y = pair
    return {
        "type": "scatter",
        "name": "Gaussian means",
        "x": [g.mean[x] for g in gaussians],
        "y": [g.mean[y] for g in gaussians],
        "mode": "markers",
        "marker": {"symbol": "x", "size": 7, "color": "black"},
        "text": [f"ALP {g.alp:.3f}, weight {g.weight:.2f} ({g.source})" for g in gaussians],
        "hovertemplate": "%{text}<extra></extra>",
        "showlegend": False,
    }


def task_space_figure(
    names: Sequence[str],
    low: Sequence[float],
    high: Sequence[float],
    pair: tuple[int, int],
    tasks: np.ndarray,
    rewards: np.ndarray,
    reward_range: tuple[float, float],
    gaussians: Sequence[GaussianView],
    alp_max: float,
    title: str = "",
    shapes: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The recent tasks over the two dimensions ``pair``, coloured by return, on the
    current mixture's ellipses coloured by ALP (``shapes``: those ellipses, already made
    by :func:`ellipse_shapes` for this pair)."""
    x, y = pair
    tasks = np.asarray(tasks, dtype=np.float64).reshape(-1, len(low))
    points = {
        "type": "scattergl" if len(tasks) > 2000 else "scatter",
        "name": "recent tasks",
        "x": packed(tasks[:, x]),
        "y": packed(tasks[:, y]),
        "mode": "markers",
        "marker": {
            "size": 6,
            "color": packed(rewards),
            "cmin": reward_range[0],
            "cmax": reward_range[1],
            "colorscale": RETURN_SCALE,
            "showscale": True,
            "colorbar": {"title": {"text": "return"}, "x": 1.15, "len": 0.45, "y": 0.75},
            "line": {"width": 0},
        },
        "hovertemplate": "(%{x}, %{y}) return %{marker.color}<extra></extra>",
        "showlegend": False,
    }
    return {
        "data": [points, _means_trace(gaussians, pair), _alp_bar(alp_max)],
        "layout": {
            "title": {"text": title, "x": 0.01, "xanchor": "left"},
            **_axes(names, low, high, pair),
            "shapes": ellipse_shapes(gaussians, pair, alp_max) if shapes is None else shapes,
            "margin": {**_MARGIN, "r": 120},
            "uirevision": f"tasks-{x}-{y}",
        },
    }


def history_figure(
    names: Sequence[str],
    low: Sequence[float],
    high: Sequence[float],
    pair: tuple[int, int],
    fits: Sequence[Fit],
    alp_max: float,
) -> dict[str, Any]:
    """The ALP-GMM refits as a slider: each step shows that refit's ellipses."""
    if not fits:
        return _empty("no refit yet: the teacher samples uniformly")
    shapes = [ellipse_shapes(fit.gaussians, pair, alp_max) for fit in fits]
    steps = [
        {
            "method": "relayout",
            "label": str(fit.episode),
            "args": [
                {
                    "shapes": shapes[t],
                    "title.text": f"refit {t + 1} of {len(fits)}, at episode {fit.episode}",
                }
            ],
        }
        for t, fit in enumerate(fits)
    ]
    last = len(fits) - 1
    return {
        "data": [_alp_bar(alp_max, length=1.0)],
        "layout": {
            "title": {
                "text": f"refit {last + 1} of {len(fits)}, at episode {fits[-1].episode}",
                "x": 0.01,
                "xanchor": "left",
            },
            **_axes(names, low, high, pair),
            "shapes": shapes[last],
            "sliders": [
                {
                    "active": last,
                    "steps": steps,
                    "currentvalue": {"prefix": "episode "},
                    "pad": {"t": 50},
                }
            ],
            "margin": {**_MARGIN, "r": 80, "b": 100},
        },
    }


def returns_figure(
    episodes: np.ndarray,
    returns: np.ndarray,
    reward_range: tuple[float, float],
    window: int = 50,
    dots: int = 500,
    line_points: int = 500,
) -> dict[str, Any]:
    """The latest ``dots`` episodes' returns (dots) and the running mean of all of them
    over ``window`` episodes (a line of at most ``line_points`` points)."""
    episodes = np.asarray(episodes, dtype=np.float64)
    returns = np.asarray(returns, dtype=np.float64)
    data: list[dict[str, Any]] = [
        {
            "type": "scatter",
            "name": "return",
            "x": packed(episodes[-dots:]),
            "y": packed(returns[-dots:]),
            "mode": "markers",
            "marker": {"size": 3, "color": "rgba(31, 119, 180, 0.35)"},
        }
    ]
    if len(returns):
        width = min(window, len(returns))
        mean = np.convolve(returns, np.ones(width) / width, mode="valid")
        at = episodes[width - 1 :]
        if len(mean) > line_points:  # evenly thinned, the latest point kept
            keep = np.linspace(0, len(mean) - 1, line_points).round().astype(int)
            mean, at = mean[keep], at[keep]
        data.append(
            {
                "type": "scatter",
                "name": f"running mean ({width})",
                "x": packed(at),
                "y": packed(mean),
                "mode": "lines",
                "line": {"color": "#d62728", "width": 2},
            }
        )
    return {
        "data": data,
        "layout": {
            "xaxis": {"title": {"text": "episode"}},
            "yaxis": {"title": {"text": "return"}, "range": list(reward_range)},
            "margin": _MARGIN,
            "legend": {"orientation": "h", "y": 1.1},
            "uirevision": "returns",
        },
    }


def in_list_figure(in_list: InList) -> dict[str, Any]:
    """The IN list C: one bar per entry (its threshold R), the current one highlighted."""
    n = len(in_list.gmms)
    if n == 0:
        return _empty("the IN list is empty (no Gaussian of the prior passed delta_LP)")
    pooled = in_list.variant == "p"
    colours = ["#d62728" if (pooled or t == in_list.index) else "#9ecae1" for t in range(n)]
    current = "all pooled (IN-P)" if pooled else f"position {in_list.index + 1} of {n}"
    return {
        "data": [
            {
                "type": "bar",
                "x": list(range(1, n + 1)),
                "y": _round(in_list.thresholds or [0.0] * n, 3),
                "marker": {"color": colours},
                "text": [f"{len(g)} Gaussians" for g in in_list.gmms],
                "hovertemplate": "entry %{x}: R %{y}, %{text}<extra></extra>",
            }
        ],
        "layout": {
            "title": {"text": f"IN list: {current}", "x": 0.01, "xanchor": "left"},
            "xaxis": {"title": {"text": "entry of C"}, **({"dtick": 1} if n <= 20 else {})},
            "yaxis": {"title": {"text": "threshold R (normalised return)"}},
            "margin": _MARGIN,
        },
    }


def stages_figure(stages: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The run graph's stages as horizontal bars: the share of each stage's budget spent,
    coloured by its state."""
    colours = {"done": "#2ca02c", "running": "#1f77b4", "queued": "#c7c7c7", "failed": "#d62728"}
    if not stages:
        return _empty("no stage")
    fraction = [
        1.0 if s["state"] == "done" else (s["used"] / s["cost"] if s["cost"] else 0.0)
        for s in stages
    ]
    return {
        "data": [
            {
                "type": "bar",
                "orientation": "h",
                "y": [s["key"] for s in stages],
                "x": _round(fraction, 3),
                "marker": {"color": [colours.get(s["state"], "#7f7f7f") for s in stages]},
                "text": [s["state"] for s in stages],
                "textposition": "auto",
                "hovertemplate": "%{y}: %{x:.0%} (%{text})<extra></extra>",
            }
        ],
        "layout": {
            "xaxis": {"range": [0, 1], "tickformat": ".0%", "title": {"text": "budget spent"}},
            "yaxis": {"autorange": "reversed", "automargin": True},
            "height": max(250, 22 * len(stages) + 80),
            "margin": {**_MARGIN, "l": 10},
        },
    }


def scores_figure(curves: Sequence[dict[str, Any]], unit: str) -> dict[str, Any]:
    """Each run's test score (% of the test set mastered) against the budget it used."""
    if not curves:
        return _empty("no evaluation yet")
    return {
        "data": [
            {
                "type": "scatter",
                "mode": "lines+markers",
                "name": c["run_id"],
                "legendgroup": c["condition"],
                "x": c["used"],
                "y": _round(c["score"], 2),
                "marker": {"size": 4},
            }
            for c in curves
        ],
        "layout": {
            "xaxis": {"title": {"text": unit}},
            "yaxis": {"title": {"text": "test score (% mastered)"}, "rangemode": "tozero"},
            "margin": _MARGIN,
            "uirevision": "scores",
        },
    }


def _empty(message: str) -> dict[str, Any]:
    return {
        "data": [],
        "layout": {
            "xaxis": {"visible": False},
            "yaxis": {"visible": False},
            "annotations": [
                {
                    "text": message,
                    "showarrow": False,
                    "xref": "paper",
                    "yref": "paper",
                    "x": 0.5,
                    "y": 0.5,
                }
            ],
            "margin": _MARGIN,
        },
    }
