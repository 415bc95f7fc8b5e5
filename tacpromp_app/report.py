"""What a run reports: results.json, results.md and the figures (files and TensorBoard)."""
from __future__ import annotations

import json
from pathlib import Path

from tacpromp_torch.checkpoint import atomic_write

from . import figures
from .evaluation import MEASURES


def results_markdown(results: dict) -> str:
    exp = results["experiment"]
    paper = results["paper"] or {}
    lines = [f"# Results: {exp}", "",
             f"Components: {results['n_components']} (chosen: {results['n_components_rule']}); "
             f"interaction recognition: {results['recognition_rate']}", "",
             f"Robot trajectories {results['scored']}; mean +- 2 sigma over the successful test "
             "demos, failures counted apart. Eq. (12) at the conditioned (final) step; `_traj`: "
             "over the whole trajectory (the paper's numbers stand beside the first).", "",
             "| measure | ProMPs (this run) | TacProMPs (this run) | ProMPs (paper) | TacProMPs (paper) |",
             "|---|---|---|---|---|"]

    def fmt(v):
        return "n/a" if v is None else f"{v[0]:.3f} +- {v[1]:.3f}"

    t = results["table"]
    for m in MEASURES:
        lines.append(f"| {m} | {fmt(t['promp'].get(m))} | {fmt(t['tacpromp'].get(m))} | "
                     f"{fmt(paper.get('promp', {}).get(m))} | "
                     f"{fmt(paper.get('tacpromp', {}).get(m))} |")
    lines.append(f"| failures | {t['promp']['failures']}/{t['promp']['n_test']} | "
                 f"{t['tacpromp']['failures']}/{t['tacpromp']['n_test']} | | |")
    lines += ["", "Every execution, failed ones included:", "",
              "| measure | ProMPs (this run) | TacProMPs (this run) |", "|---|---|---|"]
    for m in MEASURES:
        lines.append(f"| {m} | {fmt(t['promp']['all'].get(m))} | "
                     f"{fmt(t['tacpromp']['all'].get(m))} |")
    rows = [r for r in results["per_demo"] if r.get("failure")
            or (r.get("interaction") is not None and r["interaction"] != r["label"])]
    if rows:
        lines += ["", "Failed or misrecognised executions (where each began):", "",
                  "| model | test demo | interaction -> recognised | failure | objects moved "
                  "(first step) | bridged stretches | Delta_a^p (cm) |", "|---|---|---|---|---|---|---|"]
        for r in rows:
            moved = ", ".join(f"{k} {v}" for k, v in r.get("object_moved", {}).items()) or "-"
            lines.append(f"| {r['model']} | {r['demo']} | {r['label']} -> "
                         f"{'-' if r.get('interaction') is None else r['interaction']} | "
                         f"{r.get('failure') or '-'} | {moved} | {r.get('bridged') or '-'} | "
                         f"{r.get('arm_position_cm', float('nan')):.2f} |")
    lo = results["loocv"]
    if lo["n_components"]:
        lines += ["", "LOOCV RMSE (hand + arm, raw units):", "",
                  "| n | " + " | ".join(map(str, lo["n_components"])) + " |",
                  "|---|" + "---|" * len(lo["n_components"]),
                  "| RMSE | " + " | ".join(f"{v:.4f}" for v in lo["rmse_mean"]) + " |"]
    return "\n".join(lines) + "\n"


def write_results(results: dict, run_dir: Path, writers) -> str:
    """results.json and results.md in ``run_dir``, the table as text of every TensorBoard
    ``writers``; returns the markdown."""
    atomic_write(run_dir / "results.json",
                 lambda tmp: Path(tmp).write_text(json.dumps(results, indent=2)))
    md = results_markdown(results)
    atomic_write(run_dir / "results.md", lambda tmp: Path(tmp).write_text(md))
    for writer in writers:
        writer.add_text("results", md)
        writer.flush()
    return md


def make_figures(models: dict, demos, lo, n_components: int, run_dir: Path, writer) -> None:
    """run_dir/figures/*.png (and into TensorBoard ``writer``, if any): the LOOCV curve (Figs. 5,
    8) and predictions (Fig. 6) where ``lo`` (a LOOCVResult) is given, and conditioning (Fig. 4)
    of the mixture on the final tactile state of the first training demo."""
    fig_dir = run_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    figs = {}
    if lo is not None:
        scores = lo.summary()
        figs["loocv_rmse"] = figures.loocv_curve(scores, n_components)
        if writer is not None:
            for n, (m, s) in scores.items():
                writer.add_scalar("loocv/rmse_mean", m, n)
                writer.add_scalar("loocv/rmse_std", s, n)
        arm0 = models["tacpromp"].layout.slices["arm"].start
        if 1 in lo.predictions and n_components in lo.predictions:
            # Fig. 6 on the position coordinate where the grasps differ most
            axis = int(lo.ground_truth[:, -1, arm0:arm0 + 3].var(0).argmax())
            figs["loocv_predictions_arm"] = figures.loocv_predictions(
                lo.ground_truth, {"single Gaussian (ProMPs)": lo.predictions[1],
                                  f"mixture of {n_components} (TacProMPs)":
                                  lo.predictions[n_components]}, arm0 + axis,
                f"arm {'xyz'[axis]} [m]")
    model = models["tacpromp"]
    raw = model.preprocess(demos)[0]
    target = raw[0, -1, model.layout.slices["tactile"]]
    post = model.condition({"tactile": target})
    prior_mean, prior_var = model.trajectory_distribution()
    c = int(post.component)
    tac0, hand0, arm0 = (model.layout.slices[g].start for g in ("tactile", "hand", "arm"))
    channels = [tac0 + 2, tac0 + 14, arm0, arm0 + 4, hand0 + 4]
    names = ["thumb z [mN]", "little z [mN]", "arm x [m]", "arm q_x", "ring+little [rad]"]
    observed = {ch: ([model.num_steps - 1], [float(target[ch - tac0])])
                for ch in channels if ch < tac0 + 15}
    figs["conditioning"] = figures.conditioning(raw, prior_mean[c], prior_var[c], post.mean,
                                                post.variance, channels, names, observed)
    for name, fig in figs.items():
        fig.savefig(fig_dir / f"{name}.png", dpi=110)
        if writer is not None:
            writer.add_figure(name, fig)
    if writer is not None:
        writer.flush()
