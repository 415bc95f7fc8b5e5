"""Figures like the paper's: LOOCV curve (Figs. 5, 8), conditioning (Fig. 4), LOOCV predictions
(Fig. 6). Each function returns a :class:`matplotlib.figure.Figure` that belongs to no pyplot
window (``fig.savefig`` renders it; the user's matplotlib backend is left alone)."""
from __future__ import annotations

from typing import Mapping, Sequence

import torch
from matplotlib.figure import Figure


def loocv_curve(scores: Mapping[int, tuple[float, float]], chosen: int | None = None,
                title: str = "LOOCV RMSE of the predicted robot trajectories"):
    ns = sorted(scores)
    mean = [scores[n][0] for n in ns]
    std = [scores[n][1] for n in ns]
    fig = Figure(figsize=(6, 3.5))
    ax = fig.subplots()
    ax.errorbar(ns, mean, yerr=std, marker="o", capsize=3)
    if chosen is not None:
        ax.axvline(chosen, color="tab:red", ls="--", label=f"chosen: {chosen}")
        ax.legend()
    ax.set_xlabel("number of components")
    ax.set_ylabel("RMSE (raw units)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def conditioning(demos: torch.Tensor, prior_mean: torch.Tensor, prior_var: torch.Tensor,
                 post_mean: torch.Tensor, post_var: torch.Tensor, channels: Sequence[int],
                 names: Sequence[str], observed: Mapping[int, tuple[Sequence[int], torch.Tensor]]
                 | None = None):
    """Fig. 4: demos (N, T, D) above; prior (pink) and posterior (yellow, mean black) below.

    ``observed`` maps a channel to (steps, values) drawn as red dots.
    """
    t = torch.linspace(0, 1, demos.shape[1])
    fig = Figure(figsize=(3.2 * len(channels), 5))
    axes = fig.subplots(2, len(channels), squeeze=False)
    for j, (c, name) in enumerate(zip(channels, names)):
        top, bottom = axes[0, j], axes[1, j]
        for d in demos:
            top.plot(t, d[:, c], lw=0.7, alpha=0.6)
        top.set_title(name)
        for mean, var, color in ((prior_mean, prior_var, "tab:pink"),
                                 (post_mean, post_var, "gold")):
            sd = 2 * var[:, c].clamp_min(0).sqrt()
            bottom.fill_between(t, mean[:, c] - sd, mean[:, c] + sd, color=color, alpha=0.5)
        bottom.plot(t, prior_mean[:, c], color="tab:pink", lw=1)
        bottom.plot(t, post_mean[:, c], color="black", lw=1.2)
        if observed and c in observed:
            steps, values = observed[c]
            bottom.scatter(t[list(steps)], values, color="red", zorder=5, s=18)
        bottom.set_xlabel("phase")
    axes[0, 0].set_ylabel("demonstrations")
    axes[1, 0].set_ylabel("prior / posterior")
    fig.tight_layout()
    return fig


def loocv_predictions(truth: torch.Tensor, predictions: Mapping[str, torch.Tensor], channel: int,
                      name: str):
    """Fig. 6: demonstrated trajectories (grey) and their LOOCV predictions, one panel per model."""
    t = torch.linspace(0, 1, truth.shape[1])
    fig = Figure(figsize=(4.5 * len(predictions), 3.5))
    axes = fig.subplots(1, len(predictions), squeeze=False, sharey=True)
    for ax, (label, pred) in zip(axes[0], predictions.items()):
        for d in truth:
            ax.plot(t, d[:, channel], color="grey", lw=0.8, alpha=0.6)
        for p in pred:
            ax.plot(t, p[:, channel], color="tab:blue", lw=0.8, alpha=0.7)
        ax.set_title(f"{label}: {name}")
        ax.set_xlabel("phase")
    axes[0, 0].set_ylabel(name)
    fig.tight_layout()
    return fig
