"""One experiment end to end: simulated demonstrations (cached) or a user's own -> LOOCV over
the number of components -> Lightning EM fits of the mixture (TacProMPs) and of the single
primitive (ProMPs) -> checkpoints -> evaluation on new test demonstrations, executed in
simulation or scored as predicted (a user's data without test demos: the LOOCV is the score)
-> results.json, results.md, figures, TensorBoard.
"""
from __future__ import annotations

import time
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from tacpromp_torch import TacProMPMixture
from tacpromp_torch.checkpoint import load_checkpoint, save_model
from tacpromp_torch.lightning import DemoDataModule, EMModule
from tacpromp_torch.selection import loocv

from .config import ConfigError, build_model, model_kwargs, run_directory, validate
from .console import Console
from .datasets import load_demos
from .evaluation import evaluate
from .report import console_table, log_em_curve, log_hparams, make_figures, write_results


def choose_components(scores: dict[int, tuple[float, float]], tolerance: float) -> int:
    """The smallest n whose LOOCV RMSE is within ``tolerance`` of the best over the candidates."""
    best = min(m for m, _ in scores.values())
    return min(n for n, (m, _) in scores.items() if m <= best * (1 + tolerance))


def fit(cfg: DictConfig, model: TacProMPMixture, demos, run_dir: Path, name: str):
    """Fit through the configured Lightning Trainer (``cfg.trainer``, ``cfg.logger``,
    ``cfg.callbacks``): TensorBoard logs, per-iteration checkpoints, resumable. Returns the
    fitted model and the logger."""
    ckpt_dir = run_dir / "checkpoints" / f"em-{name}"
    callbacks = [instantiate(c, **({"dirpath": str(ckpt_dir)} if key == "model_checkpoint" else {}))
                 for key, c in cfg.callbacks.items()]
    logger = (instantiate(cfg.logger, save_dir=str(run_dir), version=name)
              if cfg.logger is not None else False)
    # quiet, the stage line stands for Lightning's progress bar (which would go to the log)
    bar = cfg.trainer.get("enable_progress_bar", True) and cfg.verbose
    trainer = instantiate(cfg.trainer, max_epochs=model.max_iter + 1, logger=logger,
                          callbacks=callbacks, enable_progress_bar=bar)
    last = ckpt_dir / "last.ckpt"
    module = EMModule(model)
    trainer.fit(module, datamodule=DemoDataModule(demos, cfg.data.batch_size),
                ckpt_path=str(last) if (cfg.resume and last.is_file()) else None)
    return module.model, trainer.logger


def select_components(cfg: DictConfig, demos):
    """(n_components, the rule that gave it, LOOCV result or None)."""
    n_cfg, lo = cfg.model.n_components, None
    if cfg.eval.loocv.enabled or n_cfg == "auto":
        top = min(cfg.eval.loocv.max_components, len(demos) - 1)
        lo = loocv(demos, range(1, top + 1), progress=cfg.progress_bar,
                   method=cfg.eval.loocv.method, **model_kwargs(cfg))
    if n_cfg == "auto":
        n = choose_components(lo.summary(), cfg.eval.loocv.tolerance)
        rule = f"LOOCV, smallest n within {100 * cfg.eval.loocv.tolerance:g}% of the best RMSE"
    else:
        n, rule = int(n_cfg), "given"
    if n > len(demos):
        raise ConfigError(f"model.n_components={n} but only {len(demos)} demos")
    return n, rule, lo


MODELS = {"tacpromp": "TacProMPs", "promp": "ProMPs"}


def train(cfg: DictConfig) -> dict:
    """Run one experiment; returns the results dict (also written to run_dir/results.json).

    The console shows a header, one line per stage with its time, progress bars, the results
    table and where everything was written; the resolved config and the detail (per-demo lines,
    PyBullet's and Lightning's messages) go to run_dir/config.yaml and run_dir/train.log
    (``verbose=true`` prints them too)."""
    cfg = validate(cfg)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    run_dir = run_directory(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    config = OmegaConf.to_yaml(cfg, resolve=True)
    (run_dir / "config.yaml").write_text(config)
    with Console(run_dir / "train.log", cfg.verbose, cfg.progress_bar) as con:
        con.line(f"TacProMPs experiment: {cfg.experiment}")
        con.line(f"run dir: {run_dir}")
        con.detail(config)
        return experiment(cfg, run_dir, con)


def experiment(cfg: DictConfig, run_dir: Path, con: Console) -> dict:
    """The stages of :func:`train`: data, components, fit, evaluation, figures, report."""
    t_start = time.perf_counter()
    with con.stage("data") as say, con.shown():
        train_ds, demos, train_path = load_demos(cfg, "train", cfg.model.layout, con.detail)
        say.append(f"{len(demos)} training demos from {train_path}")
    timings = {"data_s": time.perf_counter() - t_start}

    t0 = time.perf_counter()   # LOOCV over the number of components (Figs. 5 and 8)
    with con.stage("components") as say, con.shown():
        n_components, rule, lo = select_components(cfg, demos)
        say.append(f"{n_components} ({rule})")
    scores = lo.summary() if lo is not None else {}
    timings["loocv_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()   # the two models, same data, same noise
    models, loggers = {}, {}
    with con.stage("fit") as say:
        for name, n in (("tacpromp", n_components), ("promp", 1)):
            ckpt = run_dir / f"{name}.ckpt"
            if cfg.resume and ckpt.is_file():
                models[name] = load_checkpoint(ckpt)[0]
                say.append(f"{MODELS[name]} reused from {ckpt.name}")
                continue
            models[name], loggers[name] = fit(cfg, build_model(cfg, n), demos, run_dir, name)
            save_model(models[name], ckpt, {"experiment": cfg.experiment, "arm": cfg.data.arm,
                                            "layout": dict(cfg.model.layout),
                                            "n_demos": len(demos), "dataset": str(train_path)})
            k = models[name].n_iter_
            say.append(f"{MODELS[name]} {n} component{'s' * (n > 1)}, "
                       f"{k} EM iteration{'s' * (k != 1)}")
            con.detail(f"{name}: {models[name].n_iter_} EM iterations, log-likelihood "
                       f"{models[name].log_likelihood_:.1f}; checkpoint {ckpt}")
    timings["fit_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()   # evaluation on new test demonstrations, executed in simulation
    with con.stage("evaluate") as say:
        with con.shown():
            test_ds, test_demos, test_path = load_demos(cfg, "test", cfg.model.layout, con.detail)
        if test_demos is None:
            ev = {"table": None, "per_demo": [], "component_interactions": {},
                  "scored": "LOOCV only (no test demonstrations: data.test_path not given)"}
            say.append("no test demos (data.test_path not given): LOOCV only")
        else:
            ev = evaluate(cfg, models, demos, train_ds.labels, test_ds, test_demos, con)
            say.append(f"{len(test_demos)} test demos from {test_path}, {ev['scored']}")
    timings["evaluate_s"] = time.perf_counter() - t0

    results = {
        "experiment": cfg.experiment, "n_components": n_components, "n_components_rule": rule,
        "recognition_rate": ev["table"]["tacpromp"]["recognition_rate"] if ev["table"] else None,
        "loocv": {"n_components": sorted(scores),
                  "rmse_mean": [scores[n][0] for n in sorted(scores)],
                  "rmse_std": [scores[n][1] for n in sorted(scores)]},
        "table": ev["table"], "scored": ev["scored"], "per_demo": ev["per_demo"],
        "component_interactions": {str(k): v for k, v in ev["component_interactions"].items()},
        "n_train": len(demos), "train_dataset": str(train_path),
        "test_dataset": str(test_path) if test_path is not None else None,
        "paper": OmegaConf.to_container(cfg.paper) if cfg.paper is not None else None,
        "timings_s": timings,
    }
    writers = {name: lg.experiment for name, lg in loggers.items() if lg}
    written = []
    if cfg.eval.figures:
        t0 = time.perf_counter()
        with con.stage("figures") as say:
            written = make_figures(models, demos, lo, n_components, run_dir,
                                   writers.get("tacpromp"))
            say.append(f"{len(written)} in {run_dir / 'figures'}")
        timings["figures_s"] = time.perf_counter() - t0
    for name, lg in loggers.items():
        if lg:
            log_em_curve(models[name], lg.experiment)
            log_hparams(lg, cfg, results, name)
    timings["total_s"] = time.perf_counter() - t_start
    md = write_results(results, run_dir, writers.values())
    con.detail(md)
    con.line()
    for text in console_table(results):
        con.line(text)
    con.line()
    con.line(f"results:     {run_dir / 'results.md'} (and results.json); "
             f"{timings['total_s']:.0f} s in all")
    if written:
        con.line(f"figures:     {run_dir / 'figures'}/ ({', '.join(p.name for p in written)})")
    con.line(f"checkpoints: {', '.join(str(run_dir / f'{m}.ckpt') for m in models)}")
    if loggers:
        con.line(f"tensorboard: tensorboard --logdir {run_dir / 'tensorboard'}")
    con.line(f"details:     {con.log_path} (config: {run_dir / 'config.yaml'})")
    return results
