"""Figures like the paper's: LOOCV curve (Figs. 5, 8), conditioning (Fig. 4), LOOCV predictions
(Fig. 6), and the EM log-likelihood per iteration. Each function returns a
:class:`matplotlib.figure.Figure` that belongs to no pyplot window (``fig.savefig`` renders it;
the user's matplotlib backend is left alone). Every figure names what it draws in a legend and
the unit of every axis, so it reads without the code."""
from __future__ import annotations

from typing import Mapping, Sequence

import torch
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

PHASE = "phase (0: start of the motion, 1: final grasp)"


def loocv_curve(scores: Mapping[int, tuple[float, float]], chosen: int | None = None,
                n_demos: int | None = None,
                title: str = "Leave-one-out error against the number of components",
                grasp: Mapping[int, tuple[float, float]] | None = None,
                chosen_by: str = "trajectory"):
    """Figs. 5 / 8: the LOOCV RMSE (mean and 1 s.d. over the held-out demos) per number of
    components, in the unit it is computed in: sqrt(mean_t ||q_pred - q_true||^2) over the hand
    [rad] and arm [m, unit quaternion] channels, raw values in one norm. With ``grasp`` (the
    same demos' error of the predicted robot state at the step conditioned on,
    ``LOOCVResult.summary("grasp")``) that curve too, on its own axis; ``chosen_by`` names the
    curve the chosen number came from (``"trajectory"`` or ``"grasp"``; ``"given"``: the number
    was set, not chosen)."""
    ns = sorted(scores)
    mean = [scores[n][0] for n in ns]
    std = [scores[n][1] for n in ns]
    fig = Figure(figsize=(6.4, 4.8 if grasp else 4.4), layout="constrained")
    ax = fig.subplots()
    held = f"the {n_demos} held-out demos" if n_demos else "the held-out demos"
    ax.errorbar(ns, mean, yerr=std, marker="o", ms=4, capsize=3,
                label=f"LOOCV RMSE over every step: mean over {held}; error bars: +-1 s.d.")
    if grasp:
        gx = ax.twinx()
        gn = sorted(grasp)
        gx.plot(gn, [grasp[n][0] for n in gn], marker="s", ms=4, color="tab:green",
                label="LOOCV grasp error (robot state at the conditioned step): mean, right axis")
        gx.set_ylabel("grasp error of hand + arm, raw units", color="tab:green")
    if chosen is not None:
        label = (f"given: {chosen} components" if chosen_by == "given" else
                 f"chosen: {chosen} components (by the "
                 f"{'grasp error' if chosen_by == 'grasp' else 'RMSE'})")
        ax.axvline(chosen, color="tab:red", ls="--", label=label)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("number of components")
    ax.set_ylabel("RMSE of hand + arm, raw units\n(rad; m and unit quaternion)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.legend(loc="outside lower center", ncol=1, frameon=False)
    return fig


def conditioning(demos: torch.Tensor, prior_mean: torch.Tensor, prior_var: torch.Tensor,
                 post_mean: torch.Tensor, post_var: torch.Tensor, channels: Sequence[int],
                 names: Sequence[str], observed: Mapping[int, tuple[Sequence[int], torch.Tensor]]
                 | None = None, component: int | None = None):
    """Fig. 4: the demonstrations (N, T, D) above; below, the prior of the chosen component and
    the posterior after conditioning (mean and 2 sigma bands) with the observed points.

    ``names`` are the channels' labels with their units (``"thumb z [mN]"``); ``observed`` maps
    a channel to (steps, values): the desired tactile state conditioned on.
    """
    t = torch.linspace(0, 1, demos.shape[1])
    fig = Figure(figsize=(3.2 * len(channels), 5.8), layout="constrained")
    axes = fig.subplots(2, len(channels), squeeze=False, sharex=True)
    prior = f"prior of component {component}" if component is not None else "prior"
    for j, (c, name) in enumerate(zip(channels, names)):
        top, bottom = axes[0, j], axes[1, j]
        for d in demos:
            top.plot(t, d[:, c], color="tab:gray", lw=0.7, alpha=0.5)
        top.set_title(name)
        top.set_ylabel(name)
        for mean, var, color in ((prior_mean, prior_var, "tab:pink"),
                                 (post_mean, post_var, "gold")):
            sd = 2 * var[:, c].clamp_min(0).sqrt()
            bottom.fill_between(t, mean[:, c] - sd, mean[:, c] + sd, color=color, alpha=0.5,
                                lw=0)
        bottom.plot(t, prior_mean[:, c], color="tab:pink", lw=1)
        bottom.plot(t, post_mean[:, c], color="black", lw=1.2)
        if observed and c in observed:
            steps, values = observed[c]
            bottom.scatter(t[list(steps)], values, color="red", zorder=5, s=18)
        bottom.set_ylabel(name)
        bottom.set_xlabel("phase")
    handles = [Line2D([], [], color="tab:gray", lw=1, label=f"demonstrations ({len(demos)})"),
               Patch(color="tab:pink", alpha=0.5, label=f"{prior}: mean +- 2 sigma"),
               Patch(color="gold", alpha=0.5, label="posterior: +- 2 sigma"),
               Line2D([], [], color="black", lw=1.2, label="posterior mean"),
               Line2D([], [], color="red", marker="o", ls="", label="observed: desired final "
                      "tactile state")]
    fig.suptitle("Conditioning on the desired final tactile state (top: demonstrations; "
                 f"bottom: prior and posterior); x: {PHASE}")
    fig.legend(handles=handles, loc="outside lower center", ncol=5, frameon=False)
    return fig


def loocv_predictions(truth: torch.Tensor, predictions: Mapping[str, torch.Tensor], channel: int,
                      name: str):
    """Fig. 6: each demonstrated trajectory (grey) and its LOOCV prediction (blue), predicted
    from its final tactile state by the model fit on the other demos, one panel per model."""
    t = torch.linspace(0, 1, truth.shape[1])
    fig = Figure(figsize=(4.8 * len(predictions), 4.0), layout="constrained")
    axes = fig.subplots(1, len(predictions), squeeze=False, sharey=True)
    for ax, (label, pred) in zip(axes[0], predictions.items()):
        for d in truth:
            ax.plot(t, d[:, channel], color="tab:gray", lw=0.8, alpha=0.6)
        for p in pred:
            ax.plot(t, p[:, channel], color="tab:blue", lw=0.8, alpha=0.7)
        ax.set_title(label)
        ax.set_xlabel(PHASE)
    axes[0, 0].set_ylabel(name)
    handles = [Line2D([], [], color="tab:gray", lw=1, label="demonstrated (held out)"),
               Line2D([], [], color="tab:blue", lw=1, label="predicted from its final tactile "
                      "state by the model fit on the other demos")]
    fig.suptitle(f"Leave-one-out predictions: {name}")
    fig.legend(handles=handles, loc="outside lower center", ncol=2, frameon=False)
    return fig


def em_curve(histories: Mapping[str, Sequence[float]]):
    """The mean log-likelihood of the demos after every EM iteration of the chosen start, one
    curve (a point per iteration) per model."""
    fig = Figure(figsize=(6.4, 4.0), layout="constrained")
    ax = fig.subplots()
    for label, history in histories.items():
        ax.plot(range(1, len(history) + 1), history, marker="o",
                label=f"{label}: {len(history)} iteration{'s' * (len(history) != 1)}")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("EM iteration (the chosen start)")
    ax.set_ylabel("mean log-likelihood per demo [nats]")
    ax.set_title("EM fit: log-likelihood of the demos' basis weights")
    ax.grid(alpha=0.3)
    fig.legend(loc="outside lower center", ncol=len(histories), frameon=False)
    return fig
