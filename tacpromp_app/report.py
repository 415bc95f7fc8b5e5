"""What a run reports: results.json, results.md and the figures (files and TensorBoard)."""
from __future__ import annotations

import json
from pathlib import Path

from omegaconf import OmegaConf

from tacpromp_torch.checkpoint import atomic_write

from . import figures
from .evaluation import MEASURES


# results key -> (what it measures, unit)
MEASURE_NAMES = {
    "arm_position_cm": ("arm position Delta_a^p, eq. (12)", "cm"),
    "arm_orientation": ("arm orientation Delta_a^o, min over q, -q", "-"),
    "arm_orientation_geodesic_rad": ("arm orientation, rotation angle", "rad"),
    "arm_joints_rad": ("arm joints", "rad"),
    "hand_rad": ("hand Delta_h", "rad"),
    "tactile_N": ("ATRE Delta_s, eq. (11), norm", "N"),
    "tactile_sq_N2": ("ATRE Delta_s, eq. (11) as printed, squared", "N^2"),
}
# what the table's rows mean beyond their labels (results.md)
MEASURE_NOTES = (
    "Delta_a^o is the smaller of ||q* - q|| and ||q* + q|| (q and -q are the same rotation); "
    "'rotation angle' is the geodesic angle between the two orientations. ATRE, eq. (11), "
    "squares the norm of the tactile difference: 'as printed, squared' is that [N^2]; 'norm' "
    "is the norm itself [N], the unit of the paper's Tables I-II.")
MODELS = (("promp", "ProMPs"), ("tacpromp", "TacProMPs"))
# every row a run may report, in table order (tacpromp_app/evaluation.py: ROWS)
ROW_LABELS = (("promp", "ProMPs"), ("tacpromp", "TacProMPs"),
              ("tacpromp_start", "TacProMPs+start"), ("tacpromp_context", "TacProMPs+object"),
              ("tacpromp_context_start", "TacProMPs+obj+start"))
ROW_NOTES = {
    "tacpromp_start": "TacProMPs+start: TacProMPs with the robot's start state (the test "
                      "demo's arm pose and hand at step 0), executed from that state, the motion "
                      "blended from it (eval.start_model=blend) or conditioned on it (condition)",
    "tacpromp_context": "TacProMPs+object: the context model, conditioned on the final touch "
                        "and the measured placement of the objects",
    "tacpromp_context_start": "TacProMPs+obj+start: TacProMPs+object with the start state, "
                              "taken in the same way"}


def rows_of(table: dict) -> list[tuple[str, str]]:
    """(key, label) of the rows a results table holds, in table order."""
    return [(k, label) for k, label in ROW_LABELS if k in table]


def measure_name(m: str) -> tuple[str, str]:
    """(what, unit) of a results measure; ``*_traj``: the same over the whole trajectory."""
    base = m[:-len("_traj")] if m.endswith("_traj") else m
    what, unit = MEASURE_NAMES[base]
    return (what + ", whole trajectory" if m != base else what), unit


def recognition(results: dict, row: str = "tacpromp") -> str | None:
    """'k/n': test demos whose interaction the row ``row`` (default TacProMPs) recognised, of
    those with a label."""
    rows = [r for r in results["per_demo"] if r["model"] == row
            and r.get("interaction") is not None and r["label"] >= 0]
    if not rows:
        return None
    return f"{sum(r['interaction'] == r['label'] for r in rows)}/{len(rows)}"


def extrapolated(entry: dict) -> str:
    """'k/n': test targets of a model's table ``entry`` flagged as outside its training data."""
    return f"{entry.get('extrapolating', 0)}/{entry['n_test']}"


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v[0]:.3f} +- {v[1]:.3f}"


def _measures(table: dict) -> list[str]:
    first = table.get("tacpromp") or next(iter(table.values()))
    return [m for m in first if m in MEASURE_NAMES
            or m.removesuffix("_traj") in MEASURE_NAMES]


def paper_numbers(results: dict) -> dict | None:
    """The paper's numbers to show beside this run's: only where the run follows the paper's
    protocol (its experiments, motions executed in simulation)."""
    return results["paper"] if results["scored"] == "executed in simulation" else None


def results_markdown(results: dict) -> str:
    exp = results["experiment"]
    paper = paper_numbers(results)
    rec = recognition(results)
    lines = [f"# Results: {exp}", "",
             f"Components: {results['n_components']} (chosen: {results['n_components_rule']})"
             + (f"; interaction recognition: {rec} test demos" if rec else ""), ""]
    t = results["table"]
    if t is None:
        lines += [f"Scored: {results['scored']}. Give test demonstrations with "
                  "`data.test_path=DIR` to score the predicted trajectories against them.", ""]
    else:
        lines += [f"Robot trajectories {results['scored']}; mean +- 2 sigma over the successful "
                  "test demos, failures counted apart (and included in the second table). "
                  "Eq. (12) at the conditioned (final) step; 'whole trajectory': over all steps"
                  + (" (the paper's numbers stand beside the first)." if paper else "."), "",
                  MEASURE_NOTES, ""]
        rows = rows_of(t)
        notes = [ROW_NOTES[k] for k, _ in rows if k in ROW_NOTES]
        if notes:
            lines += ["; ".join(notes) + ".", ""]
        lines += ["| measure | unit | " + " | ".join(f"{label} (this run)" for _, label in rows)
                  + " |" + (" ProMPs (paper) | TacProMPs (paper) |" if paper else ""),
                  "|---|---|" + "---|" * len(rows) + ("---|---|" if paper else "")]
        for m in _measures(t):
            what, unit = measure_name(m)
            row = f"| {what} | {unit} | " + " | ".join(_fmt(t[k].get(m)) for k, _ in rows) + " |"
            if paper:
                row += (f" {_fmt(paper.get('promp', {}).get(m))} | "
                        f"{_fmt(paper.get('tacpromp', {}).get(m))} |")
            lines.append(row)
        lines.append("| failures | | " + " | ".join(f"{t[k]['failures']}/{t[k]['n_test']}"
                                                    for k, _ in rows) + " |"
                     + (" | |" if paper else ""))
        recs = [recognition(results, k) if k != "promp" else "" for k, _ in rows]
        if any(recs):
            lines.append("| interaction recognition | | " + " | ".join(r or "" for r in recs)
                         + " |" + (" | |" if paper else ""))
        lines.append("| targets outside the training data (extrapolated) | | "
                     + " | ".join(extrapolated(t[k]) for k, _ in rows) + " |"
                     + (" | |" if paper else ""))
        if any(t[k].get("touch_artefacts") for k, _ in rows):
            lines.append("| executions reading force that is not touch | | "
                         + " | ".join(f"{t[k].get('touch_artefacts', 0)}/{t[k]['n_test']}"
                                      for k, _ in rows) + " |" + (" | |" if paper else ""))
        if any(t[k].get("slowed") for k, _ in rows):
            lines.append("| executions slowed by the joint speed (and acceleration) limit "
                         "(eval.max_joint_speed, eval.max_joint_accel) | | "
                         + " | ".join(f"{t[k].get('slowed', 0)}/{t[k]['n_test']}"
                                      for k, _ in rows) + " |" + (" | |" if paper else ""))
        if any("start_connected" in t[k] for k, _ in rows):
            lines.append("| executions whose start joined the motion in the null space "
                         "(eval.start_connect) | | "
                         + " | ".join(f"{t[k]['start_connected']}/{t[k]['n_test']}"
                                      if "start_connected" in t[k] else "" for k, _ in rows)
                         + " |" + (" | |" if paper else ""))
        lines += ["", "A test target is outside the training data where its Mahalanobis distance "
                  "under the chosen component exceeds the chi-square threshold of the model "
                  "(``posterior.extrapolating``): its motion is an extrapolation of the "
                  "linear-Gaussian model, not an inference."]
        lines += ["", "Every execution, failed ones included (a motion refused before its first "
                  "step is scored as the robot standing at its home posture, hand open, touching "
                  "nothing, for the whole trajectory):", "",
                  "| measure | unit | " + " | ".join(f"{label} (this run)" for _, label in rows)
                  + " |", "|---|---|" + "---|" * len(rows)]
        for m in _measures(t):
            what, unit = measure_name(m)
            lines.append(f"| {what} | {unit} | "
                         + " | ".join(_fmt(t[k]["all"].get(m)) for k, _ in rows) + " |")
        lines.append("| test demos scored (failed; refused before the first step) | | "
                     + " | ".join(f"{t[k]['n_test']} ({t[k]['failures']}; "
                                  f"{t[k].get('not_moved', 0)})" for k, _ in rows)
                     + " |")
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
        lines += ["", "LOOCV RMSE of the predicted hand + arm trajectories (raw units in one "
                  "norm: rad, m, unit quaternion; mean over the held-out demos):", "",
                  "| n | " + " | ".join(map(str, lo["n_components"])) + " |",
                  "|---|" + "---|" * len(lo["n_components"]),
                  "| RMSE | " + " | ".join(f"{v:.4f}" for v in lo["rmse_mean"]) + " |"]
        if lo.get("grasp_mean"):
            lines.append("| grasp | " + " | ".join(f"{v:.4f}" for v in lo["grasp_mean"]) + " |")
            lines += ["", "grasp: the error of the predicted hand + arm state at the step "
                      "conditioned on (`eval.loocv.score=grasp` chooses by it; this run: "
                      f"{lo.get('score', 'trajectory')})."]
    return "\n".join(lines) + "\n"


def console_table(results: dict) -> list[str]:
    """The results as the console shows them: the measures at the conditioned step, failures
    and recognition (the paper's numbers beside them for the paper's experiments); with no test
    demonstrations, the LOOCV curve."""
    t, paper = results["table"], paper_numbers(results)
    if t is None:
        lo = results["loocv"]
        out = [f"results: {results['scored']}"]
        if lo["n_components"]:
            out.append("LOOCV RMSE (hand + arm, raw units) by number of components:")
            pairs = [f"{n}: {m:.4f}" for n, m in zip(lo["n_components"], lo["rmse_mean"])]
            out += ["  " + "  ".join(pairs[i:i + 8]) for i in range(0, len(pairs), 8)]
        return out
    rows = rows_of(t)
    head = f"{'measure':<44s}{'unit':<6s}" + "".join(f"{label:<{_w(k)}s}" for k, label in rows)
    if paper:
        head += f"{'ProMPs (paper)':<19s}{'TacProMPs (paper)'}"
    how = ("motions executed in simulation" if results["scored"] == "executed in simulation"
           else "predicted trajectories scored, not executed")
    n_test = next(iter(t.values()))["n_test"]
    out = [f"results on {n_test} test demos ({how}); mean +- 2 sigma over "
           "the successful ones", head.rstrip()]
    for m in _measures(t):
        if m.endswith("_traj"):
            continue
        what, unit = measure_name(m)
        row = f"{what:<44s}{unit:<6s}" + "".join(f"{_fmt(t[k].get(m)):<{_w(k)}s}"
                                                 for k, _ in rows)
        if paper:
            row += "".join(f"{_fmt(paper.get(k, {}).get(m)):<19s}" for k, _ in MODELS)
        out.append(row.rstrip())
    every = "arm position Delta_a^p, every execution"
    if any(t[k]["all"].get("arm_position_cm") for k, _ in rows):
        out.append(f"{every:<44s}{'cm':<6s}" + "".join(
            f"{_fmt(t[k]['all'].get('arm_position_cm')):<{_w(k)}s}" for k, _ in rows).rstrip())
    out.append(f"{'failures':<50s}" + "".join(f"{t[k]['failures']}/{t[k]['n_test']}".ljust(_w(k))
                                               for k, _ in rows).rstrip())
    recs = [(recognition(results, k) if k != "promp" else None) or "" for k, _ in rows]
    if any(recs):
        out.append(f"{'interaction recognition':<50s}"
                   + "".join(r.ljust(_w(k)) for r, (k, _) in zip(recs, rows)).rstrip())
    far = {k: t[k].get("extrapolating", 0) for k, _ in rows}
    if any(far.values()):
        out.append("warning: test targets outside the training data (extrapolated): "
                   + ", ".join(f"{label} {extrapolated(t[k])}" for k, label in rows))
    odd = {k: t[k].get("touch_artefacts", 0) for k, _ in rows}
    if any(odd.values()):
        out.append("note: executions reading force that is not touch (a pad with nothing in "
                   "contact, or above the finger motors' ceiling; in the measures as read, not "
                   "failures): " + ", ".join(f"{label} {odd[k]}/{t[k]['n_test']}"
                                             for k, label in rows))
    return out


def _w(key: str) -> int:
    """Console column width of a row: the paper's two as before, the others a little wider."""
    return 19 if key in ("promp", "tacpromp") else 21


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


def make_figures(models: dict, demos, lo, n_components: int, run_dir: Path,
                 writer, chosen_by: str = "grasp") -> list[Path]:
    """run_dir/figures/*.png (and into TensorBoard ``writer``, if any): the LOOCV curve (Figs. 5,
    8) and predictions (Fig. 6) where ``lo`` (a LOOCVResult) is given, the conditioning (Fig. 4)
    of the mixture on the final tactile state of the first training demo, and the EM curves;
    ``chosen_by`` says what chose ``n_components`` (the LOOCV score that did, or ``"given"``).
    Returns the files written."""
    fig_dir = run_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    figs = {}
    if lo is not None:
        scores = lo.summary()
        grasp = lo.summary("grasp") if lo.robot is not None else None
        figs["loocv_rmse"] = figures.loocv_curve(scores, n_components, len(lo.ground_truth),
                                                 grasp=grasp, chosen_by=chosen_by)
        if writer is not None:
            for n, (m, s) in scores.items():
                writer.add_scalar("loocv/rmse_mean", m, n)
                writer.add_scalar("loocv/rmse_std", s, n)
            if grasp is not None:
                for n, (m, _) in grasp.items():
                    writer.add_scalar("loocv/grasp_mean", m, n)
        arm0 = models["tacpromp"].layout.slices["arm"].start
        if 1 in lo.predictions and n_components in lo.predictions:
            # Fig. 6 on the position coordinate where the grasps differ most
            axis = int(lo.ground_truth[:, -1, arm0:arm0 + 3].var(0).argmax())
            figs["loocv_predictions_arm"] = figures.loocv_predictions(
                lo.ground_truth, {"single Gaussian (ProMPs)": lo.predictions[1],
                                  f"mixture of {n_components} (TacProMPs)":
                                  lo.predictions[n_components]}, arm0 + axis,
                f"arm {'xyz'[axis]} position [m]")
    model = models["tacpromp"]
    raw = model.preprocess(demos)[0]
    target = raw[0, -1, model.layout.slices["tactile"]]
    post = model.condition({"tactile": target})
    prior_mean, prior_var = model.trajectory_distribution()
    c = int(post.component)
    tac0, hand0, arm0 = (model.layout.slices[g].start for g in ("tactile", "hand", "arm"))
    channels = [tac0 + 2, tac0 + 14, arm0, arm0 + 4, hand0 + 4]
    names = ["thumb force z [mN]", "little finger force z [mN]", "arm x position [m]",
             "arm orientation q_x [quaternion]", "hand: ring + little [rad]"]
    observed = {ch: ([model.num_steps - 1], [float(target[ch - tac0])])
                for ch in channels if ch < tac0 + 15}
    figs["conditioning"] = figures.conditioning(raw, prior_mean[c], prior_var[c], post.mean,
                                                post.variance, channels, names, observed, c)
    histories = {label: models[key].history_ for key, label in MODELS
                 if key in models and models[key].history_}
    if histories:
        figs["em_log_likelihood"] = figures.em_curve(histories)
    written = []
    for name, fig in figs.items():
        fig.savefig(fig_dir / f"{name}.png", dpi=110)
        written.append(fig_dir / f"{name}.png")
        if writer is not None:
            writer.add_figure(name, fig)
    if writer is not None:
        writer.flush()
    return written


def log_em_curve(model, writer) -> None:
    """The chosen EM start's log-likelihood after every iteration (``model.history_``) as the
    TensorBoard scalar ``em/log_likelihood_chosen_start``, step = iteration (1, 2, ...)."""
    for i, value in enumerate(model.history_, 1):
        writer.add_scalar("em/log_likelihood_chosen_start", value, i)
    writer.flush()


def log_hparams(logger, cfg, results: dict, name: str) -> None:
    """The run's hyper-parameters with its final metrics into TensorBoard's HParams tab (and
    ``hparams.yaml``) of the TensorBoard ``logger`` of model ``name``."""
    model = {k: v for k, v in OmegaConf.to_container(cfg.model, resolve=True).items()
             if k not in ("_target_", "layout")}
    model["n_components"] = results["n_components"] if name == "tacpromp" else 1
    params = {"experiment": cfg.experiment, "model_name": name, "seed": cfg.seed,
              "data": {"arm": cfg.data.arm, "path": str(cfg.data.path)},
              "eval": {"execute": cfg.eval.execute, "controller": cfg.eval.controller,
                       "loocv_method": cfg.eval.loocv.method}, "model": model}
    metrics = {}
    entry = (results["table"] or {}).get(name)
    if entry:
        metrics.update({f"final/{m}": v[0] for m, v in entry.items()
                        if m in MEASURES and v is not None})
        metrics["final/failures"] = entry["failures"]
        if entry["recognition_rate"] is not None:
            metrics["final/recognition_rate"] = entry["recognition_rate"]
    lo = results["loocv"]
    if lo["n_components"] and model["n_components"] in lo["n_components"]:
        metrics["final/loocv_rmse"] = lo["rmse_mean"][lo["n_components"].index(
            model["n_components"])]
    logger.log_hyperparams(params, metrics or None)
    # Lightning writes hparams.yaml once, at the end of the fit (empty then): write it anew
    (Path(logger.log_dir) / "hparams.yaml").unlink(missing_ok=True)
    logger.save()
