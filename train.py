"""Run an experiment end to end: ``python train.py +exp=hardness`` (or ``+exp=multi_object``).

Simulated demonstrations (cached) -> LOOCV over the number of components -> Lightning EM fits of
the mixture (TacProMPs) and of the single primitive (ProMPs) -> checkpoints -> evaluation on new
test demonstrations executed in simulation -> results.json, results.md, figures, TensorBoard.
``train(cfg)`` is the testable function; ``main`` is the thin Hydra entry point.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from tacpromp_torch import TacProMPMixture, load_dataset
from tacpromp_torch.checkpoint import atomic_write, load_checkpoint, save_model
from tacpromp_torch.selection import loocv

PAPER = {  # Tables I and II of the paper: mean, 2 sigma
    "hardness": {"promp": {"arm_position_cm": [7.38, 4.69], "arm_orientation": [0.27, 0.19],
                           "hand_rad": [1.44, 0.53], "tactile_N": [1.622, 1.669]},
                 "tacpromp": {"arm_position_cm": [2.97, 1.46], "arm_orientation": [0.13, 0.09],
                              "hand_rad": [1.35, 0.58], "tactile_N": [0.806, 0.386]}},
    "multi_object": {"promp": {"arm_position_cm": [32.27, 15.59],
                               "arm_orientation": [0.31, 0.12], "hand_rad": [2.33, 1.69],
                               "tactile_N": None},
                     "tacpromp": {"arm_position_cm": [4.90, 3.40],
                                  "arm_orientation": [0.10, 0.03], "hand_rad": [1.3, 1.15],
                                  "tactile_N": [1.295, 0.784]}},
}
MEASURES = ("arm_position_cm", "arm_orientation", "arm_orientation_geodesic_rad", "hand_rad",
            "tactile_N", "arm_position_cm_traj", "arm_orientation_traj",
            "arm_orientation_geodesic_rad_traj", "hand_rad_traj")


class ConfigError(ValueError):
    pass


# ----------------------------------------------------------------------------- configuration
def validate(cfg: DictConfig) -> None:
    """Check the values a typo would break, with a message that says what to fix."""
    n = cfg.model.n_components
    if not (n == "auto" or (isinstance(n, int) and not isinstance(n, bool) and n >= 1)):
        raise ConfigError(f"model.n_components must be 'auto' or an int >= 1, got {n!r}")
    if cfg.data.arm not in ("pose", "joints"):
        raise ConfigError(f"data.arm must be 'pose' or 'joints', got {cfg.data.arm!r}")
    for key in ("num_basis", "num_steps", "max_iter", "n_init"):
        v = cfg.model[key]
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"model.{key} must be a positive int, got {v!r}")
    for group, v in cfg.model.noise.items():
        if not isinstance(v, (int, float)) or not v > 0:
            raise ConfigError(f"model.noise.{group} must be a number > 0, got {v!r}")
    m = cfg.eval.loocv.max_components
    if not isinstance(m, int) or m < 1:
        raise ConfigError(f"eval.loocv.max_components must be an int >= 1, got {m!r}")
    if not 0 <= float(cfg.eval.loocv.tolerance) < 1:
        raise ConfigError(f"eval.loocv.tolerance must be in [0, 1), got {cfg.eval.loocv.tolerance}")
    if cfg.data.path is None and cfg.experiment not in PAPER:
        raise ConfigError(f"unknown experiment {cfg.experiment!r}; choose +exp=hardness or "
                          f"+exp=multi_object, or give data.path")


def run_directory(cfg: DictConfig) -> Path:
    if cfg.run_dir:
        return Path(cfg.run_dir)
    try:
        from hydra.core.hydra_config import HydraConfig
        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:  # not under @hydra.main (tests, notebooks)
        return Path("outputs") / time.strftime("%Y-%m-%d/%H-%M-%S")


def build_model(cfg: DictConfig, n_components: int) -> TacProMPMixture:
    kwargs = {}
    if cfg.data.arm == "joints":
        kwargs["orientation"] = None
    return hydra.utils.instantiate(cfg.model, n_components=n_components, _convert_="all",
                                   **kwargs)


# ----------------------------------------------------------------------------- data
def dataset_path(cfg: DictConfig, split: str) -> Path:
    user = cfg.data.path if split == "train" else cfg.data.get("test_path")
    if user:
        return Path(user)
    from sim.record import ensure_dataset
    return ensure_dataset(cfg, split)


def load_demos(cfg: DictConfig, split: str):
    path = dataset_path(cfg, split)
    ds = load_dataset(path)
    sources = {"arm": "arm_pose" if cfg.data.arm == "pose" else "arm_joints"}
    demos = ds.trajectories(dict(cfg.model.layout), sources)
    return ds, demos, path


# ----------------------------------------------------------------------------- model selection
def choose_components(scores: dict[int, tuple[float, float]], tolerance: float) -> int:
    """The smallest n whose LOOCV RMSE is within ``tolerance`` of the best over the candidates."""
    best = min(m for m, _ in scores.values())
    return min(n for n, (m, _) in scores.items() if m <= best * (1 + tolerance))


def fit(cfg: DictConfig, model: TacProMPMixture, demos, run_dir: Path, name: str):
    """Fit through Lightning (TensorBoard logs, per-iteration checkpoints, resumable)."""
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import TensorBoardLogger

    from tacpromp_torch.lightning import DemoDataModule, EMModule, strategy

    ckpt_dir = run_dir / "checkpoints" / f"em-{name}"
    last = ckpt_dir / "last.ckpt"
    trainer = L.Trainer(
        accelerator=cfg.trainer.accelerator, devices=cfg.trainer.devices,
        strategy=strategy(cfg.trainer.strategy), max_epochs=model.max_iter + 1,
        logger=TensorBoardLogger(str(run_dir), name="tensorboard", version=name),
        callbacks=[ModelCheckpoint(dirpath=str(ckpt_dir), save_last=True, save_top_k=0)],
        enable_progress_bar=bool(cfg.trainer.progress_bar), enable_model_summary=False,
        use_distributed_sampler=False, log_every_n_steps=1, num_sanity_val_steps=0)
    module = EMModule(model)
    ckpt_path = str(last) if (cfg.resume and last.is_file()) else None
    trainer.fit(module, datamodule=DemoDataModule(demos, cfg.trainer.batch_size),
                ckpt_path=ckpt_path)
    return module.model, trainer.logger


# ----------------------------------------------------------------------------- evaluation
def component_interactions(model: TacProMPMixture, demos, labels: torch.Tensor) -> dict:
    """Which interaction each component stands for: the majority label of the training demos it
    is most responsible for (labels are used for this evaluation only, never for fitting)."""
    resp = model.responsibilities(demos).argmax(-1)
    return {int(c): int(torch.mode(labels[resp == c]).values) for c in resp.unique()}


def _robot_errors(arm_kind: str, want: torch.Tensor, got: torch.Tensor, layout) -> dict:
    """Eq. (12) between a test demo (T, D) and the executed or predicted trajectories (T, D).

    Eq. (12) sums over t..t', the same limits as eq. (11), where they are the selected
    (conditioned) points: here the final step. Those are the plain keys; the ``*_traj`` keys are
    the same measures over the whole trajectory, whose first part (the transit from a random
    initial pose that touch says nothing about) weighs on both methods alike.
    """
    from tacpromp_torch.metrics import orientation_error, rmse
    hand, arm = layout.slices["hand"], layout.slices["arm"]
    out = {}
    for suffix, steps in (("", slice(-1, None)), ("_traj", slice(None))):
        w, g = want[steps], got[steps]
        out["hand_rad" + suffix] = float(rmse(w[:, hand], g[:, hand]))
        if arm_kind == "pose":
            out["arm_position_cm" + suffix] = 100 * float(rmse(w[:, arm][:, :3], g[:, arm][:, :3]))
            e = orientation_error(w[:, arm][:, 3:7], g[:, arm][:, 3:7])
            out["arm_orientation" + suffix] = float((e ** 2).mean().sqrt())
            e = orientation_error(w[:, arm][:, 3:7], g[:, arm][:, 3:7], "geodesic")
            out["arm_orientation_geodesic_rad" + suffix] = float((e ** 2).mean().sqrt())
        else:
            out["arm_joints_rad" + suffix] = float(rmse(w[:, arm], g[:, arm]))
    return out


def score_execution(arm_kind: str, want: torch.Tensor, s_star: torch.Tensor, res, layout) -> dict:
    """Errors of an executed motion against the demo it should reproduce: eq. (12) on the robot
    (arm pose from pytorch-kinematics FK of the executed joints), eq. (11) on the final tactile
    state [N], and the failure, if any (unreachable pose, object not held)."""
    from tacpromp_torch.kinematics import forward_kinematics
    from tacpromp_torch.metrics import atre

    failure = res.failure or (None if res.grasped else "object not grasped")
    if len(res.arm_joints) == 0:              # unreachable from the first step
        return {"failure": failure}
    hand, arm = layout.slices["hand"], layout.slices["arm"]
    q = torch.as_tensor(res.arm_joints, dtype=torch.float64)
    executed = torch.zeros_like(want)
    executed[:, arm] = forward_kinematics(q) if arm_kind == "pose" else q
    executed[:, hand] = torch.as_tensor(res.hand, dtype=torch.float64)
    out = _robot_errors(arm_kind, want, executed, layout)
    s_real = torch.as_tensor(res.tactile[-1], dtype=torch.float64)
    out["tactile_N"] = float(atre(s_star.double().cpu() / 1000, s_real / 1000))
    out["failure"] = failure
    # where a failure began: objects moved (first step), path stretches bridged, worst IK miss
    out["object_moved"] = res.extra.get("object_moved", {})
    out["bridged"] = [list(r) for r in res.extra.get("bridged", [])]
    if "ik_error" in res.extra:
        finite = res.extra["ik_error"][np.isfinite(res.extra["ik_error"]).all(axis=1)]
        out["ik_miss_max"] = finite.max(axis=0).tolist() if len(finite) else None
    return out


def summarise(values: list[float]) -> list[float] | None:
    if not values:
        return None
    t = torch.tensor(values, dtype=torch.float64)
    sd = float(t.std()) if len(values) > 1 else 0.0
    return [float(t.mean()), 2 * sd]


def evaluate(cfg, models: dict, train_demos, train_labels, test_ds, test_demos, run_dir: Path,
             log=print) -> dict:
    """The paper's protocol: condition on the final tactile state only, pick the most probable
    component, execute the posterior mean in simulation, compare with the test demonstration."""
    if cfg.eval.execute:
        from sim.executor import execute

    layout = models["tacpromp"].layout
    tac, hand, arm = (layout.slices[g] for g in ("tactile", "hand", "arm"))
    executed_or_predicted = "executed in simulation" if cfg.eval.execute else "predicted"
    mapping = component_interactions(models["tacpromp"], train_demos, train_labels)
    table, per_demo = {}, []
    truth = models["tacpromp"].preprocess(test_demos)[0]          # (n, T, D) raw, resampled
    # An executed motion is compared with the robot states the test demo reached: where the demo
    # records measured hand angles besides the hand commands the model learns, those.
    measured = truth
    if cfg.eval.execute and all("hand_measured" in d.arrays for d in test_ds.demos):
        sources = {"arm": "arm_pose" if cfg.data.arm == "pose" else "arm_joints",
                   "hand": "hand_measured"}
        measured = models["tacpromp"].preprocess(
            test_ds.trajectories(dict(layout.sizes), sources))[0]
    for name, model in models.items():
        rows, failures, recognised = [], [], []
        for i, demo in enumerate(test_demos):
            s_star = demo[-1, tac].to(model.mean)
            post = model.condition({"tactile": s_star}, at=-1)
            interaction = mapping.get(int(post.component), -1) if name == "tacpromp" else None
            if interaction is not None:
                recognised.append(interaction == int(test_ds.demos[i].label))
            row = {"demo": i, "label": int(test_ds.demos[i].label), "model": name,
                   "component": int(post.component), "interaction": interaction}
            if not cfg.eval.execute:  # score the prediction itself against the test demo
                row.update(_robot_errors(cfg.data.arm, truth[i], post.mean.detach().double().cpu(),
                                         layout))
                row["failure"] = None
                rows.append(row)
            else:
                # the object the test demo grasped: holding another one is a failure
                label = int(test_ds.demos[i].label)
                target = (cfg.scene.interactions[label].object
                          if 0 <= label < len(cfg.scene.interactions) else None)
                res = execute(cfg.scene, post.mean[:, arm].detach().cpu().numpy(),
                              post.mean[:, hand].detach().cpu().numpy(), arm_kind=cfg.data.arm,
                              sensor_noise=cfg.data.sensor_noise,
                              seed=int(test_ds.demos[i].seed), controller=cfg.eval.controller,
                              target=target)
                row.update(score_execution(cfg.data.arm, measured[i], s_star, res, layout))
                (failures if row["failure"] else rows).append(row)
            per_demo.append(row)
            log(f"  {name:9s} test demo {i}: interaction {row['label']} -> component "
                f"{row['component']}" + (f" ({interaction})" if interaction is not None else "")
                + (f", failure: {row['failure']}" if row.get("failure") else ""))
        entry = {m: summarise([r[m] for r in rows if m in r]) for m in MEASURES}
        # the same over every execution, failed ones included (the paper's Table II ProMPs*)
        entry["all"] = {m: summarise([r[m] for r in rows + failures if m in r])
                        for m in MEASURES}
        entry.update(failures=len(failures), n_test=len(test_demos),
                     recognition_rate=(sum(recognised) / len(recognised)) if recognised else None)
        table[name] = entry
    return {"table": table, "per_demo": per_demo, "component_interactions": mapping,
            "scored": executed_or_predicted}


def results_markdown(results: dict) -> str:
    exp = results["experiment"]
    paper = PAPER.get(exp, {})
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

    for m in MEASURES:
        t = results["table"]
        lines.append(f"| {m} | {fmt(t['promp'].get(m))} | {fmt(t['tacpromp'].get(m))} | "
                     f"{fmt(paper.get('promp', {}).get(m))} | "
                     f"{fmt(paper.get('tacpromp', {}).get(m))} |")
    t = results["table"]
    lines.append(f"| failures | {t['promp']['failures']}/{t['promp']['n_test']} | "
                 f"{t['tacpromp']['failures']}/{t['tacpromp']['n_test']} | | |")
    lines += ["", "Every execution, failed ones included:", "",
              "| measure | ProMPs (this run) | TacProMPs (this run) |", "|---|---|---|"]
    for m in MEASURES:
        lines.append(f"| {m} | {fmt(t['promp']['all'].get(m))} | "
                     f"{fmt(t['tacpromp']['all'].get(m))} |")
    rows = [r for r in results.get("per_demo", []) if r.get("failure")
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


# ----------------------------------------------------------------------------- the job
def train(cfg: DictConfig, log=print) -> dict:
    """Run one experiment; returns the results dict (also written to run_dir/results.json)."""
    validate(cfg)
    torch.set_num_threads(int(cfg.trainer.threads))
    torch.manual_seed(int(cfg.seed))
    run_dir = run_directory(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    t_start = time.perf_counter()

    train_ds, demos, train_path = load_demos(cfg, "train")
    labels = train_ds.labels
    log(f"training demonstrations: {len(demos)} from {train_path}")
    timings = {"data_s": time.perf_counter() - t_start}

    # LOOCV over the number of components (Figs. 5 and 8)
    n_cfg = cfg.model.n_components
    scores, lo = {}, None
    t0 = time.perf_counter()
    if cfg.eval.loocv.enabled or n_cfg == "auto":
        top = min(int(cfg.eval.loocv.max_components), len(demos) - 1)
        model_kw = {k: v for k, v in OmegaConf.to_container(cfg.model, resolve=True).items()
                    if k not in ("_target_", "n_components", "layout", "noise")}
        if cfg.data.arm == "joints":
            model_kw["orientation"] = None
        lo = loocv(demos, range(1, top + 1), dict(cfg.model.layout), dict(cfg.model.noise),
                   progress=bool(cfg.trainer.progress_bar), method=cfg.eval.loocv.method,
                   **model_kw)
        scores = lo.summary()
    timings["loocv_s"] = time.perf_counter() - t0
    if n_cfg == "auto":
        n_components = choose_components(scores, float(cfg.eval.loocv.tolerance))
        rule = f"LOOCV, smallest n within {100 * cfg.eval.loocv.tolerance:g}% of the best RMSE"
    else:
        n_components, rule = int(n_cfg), "given"
    if n_components > len(demos):
        raise ConfigError(f"model.n_components={n_components} but only {len(demos)} demos")
    log(f"components: {n_components} ({rule})")

    # the two models, same data, same noise
    t0 = time.perf_counter()
    models, loggers = {}, {}
    for name, n in (("tacpromp", n_components), ("promp", 1)):
        ckpt = run_dir / f"{name}.ckpt"
        if cfg.resume and ckpt.is_file():
            models[name] = load_checkpoint(ckpt)[0]
            log(f"{name}: reusing {ckpt}")
            continue
        models[name], loggers[name] = fit(cfg, build_model(cfg, n), demos, run_dir, name)
        save_model(ckpt, models[name], {"experiment": cfg.experiment, "arm": cfg.data.arm,
                                        "layout": dict(cfg.model.layout),
                                        "n_demos": len(demos), "dataset": str(train_path)})
        log(f"{name}: {models[name].n_iter_} EM iterations, log-likelihood "
            f"{models[name].log_likelihood_:.1f}; checkpoint {ckpt}")
    timings["fit_s"] = time.perf_counter() - t0

    # evaluation on new test demonstrations, executed in simulation
    t0 = time.perf_counter()
    test_ds, test_demos, test_path = load_demos(cfg, "test")
    log(f"test demonstrations: {len(test_demos)} from {test_path}")
    ev = evaluate(cfg, models, demos, labels, test_ds, test_demos, run_dir, log)
    timings["evaluate_s"] = time.perf_counter() - t0

    results = {
        "experiment": str(cfg.experiment), "n_components": n_components,
        "n_components_rule": rule,
        "recognition_rate": ev["table"]["tacpromp"]["recognition_rate"],
        "loocv": {"n_components": sorted(scores), "rmse_mean": [scores[n][0] for n in
                                                                 sorted(scores)],
                  "rmse_std": [scores[n][1] for n in sorted(scores)]},
        "table": ev["table"], "scored": ev["scored"], "per_demo": ev["per_demo"],
        "component_interactions": {str(k): v for k, v in ev["component_interactions"].items()},
        "n_train": len(demos), "train_dataset": str(train_path), "test_dataset": str(test_path),
        "paper": PAPER.get(str(cfg.experiment)), "timings_s": timings,
    }
    if cfg.eval.figures:
        t0 = time.perf_counter()
        make_figures(cfg, models, demos, lo, n_components, run_dir, loggers)
        timings["figures_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start
    atomic_write(run_dir / "results.json",
                 lambda tmp: Path(tmp).write_text(json.dumps(results, indent=2)))
    md = results_markdown(results)
    atomic_write(run_dir / "results.md", lambda tmp: Path(tmp).write_text(md))
    for name, lg in loggers.items():
        lg.experiment.add_text("results", md)
        lg.experiment.flush()
    log(md)
    log(f"wrote {run_dir / 'results.json'} and results.md ({timings['total_s']:.0f} s)")
    return results


def make_figures(cfg, models, demos, lo, n_components, run_dir: Path, loggers) -> None:
    from tacpromp_torch import plotting

    fig_dir = run_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    writer = loggers["tacpromp"].experiment if "tacpromp" in loggers else None
    figs = {}
    if lo is not None:
        scores = lo.summary()
        figs["loocv_rmse"] = plotting.loocv_curve(scores, n_components)
        if writer is not None:
            for n, (m, s) in scores.items():
                writer.add_scalar("loocv/rmse_mean", m, n)
                writer.add_scalar("loocv/rmse_std", s, n)
        arm0 = models["tacpromp"].layout.slices["arm"].start
        if 1 in lo.predictions and n_components in lo.predictions:
            # Fig. 6 on the position coordinate where the grasps differ most
            axis = int(lo.ground_truth[:, -1, arm0:arm0 + 3].var(0).argmax())
            name = "xyz"[axis]
            figs["loocv_predictions_arm"] = plotting.loocv_predictions(
                lo.ground_truth, {"single Gaussian (ProMPs)": lo.predictions[1],
                                  f"mixture of {n_components} (TacProMPs)":
                                  lo.predictions[n_components]}, arm0 + axis, f"arm {name} [m]")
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
    figs["conditioning"] = plotting.conditioning(raw, prior_mean[c], prior_var[c], post.mean,
                                                 post.variance, channels, names, observed)
    for name, fig in figs.items():
        fig.savefig(fig_dir / f"{name}.png", dpi=110)
        if writer is not None:
            writer.add_figure(name, fig)
    if writer is not None:
        writer.flush()


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> None:
    print(OmegaConf.to_yaml(cfg, resolve=True))
    try:
        train(cfg)
    except (ConfigError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
