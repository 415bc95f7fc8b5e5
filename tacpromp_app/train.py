"""One experiment end to end: simulated demonstrations (cached) -> LOOCV over the number of
components -> Lightning EM fits of the mixture (TacProMPs) and of the single primitive (ProMPs)
-> checkpoints -> evaluation on new test demonstrations executed in simulation -> results.json,
results.md, figures, TensorBoard.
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
from .datasets import load_demos
from .evaluation import evaluate
from .report import make_figures, write_results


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
    trainer = instantiate(cfg.trainer, max_epochs=model.max_iter + 1, logger=logger,
                          callbacks=callbacks)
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


def train(cfg: DictConfig, log=print) -> dict:
    """Run one experiment; returns the results dict (also written to run_dir/results.json)."""
    cfg = validate(cfg)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    run_dir = run_directory(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    t_start = time.perf_counter()

    train_ds, demos, train_path = load_demos(cfg, "train", cfg.model.layout)
    log(f"training demonstrations: {len(demos)} from {train_path}")
    timings = {"data_s": time.perf_counter() - t_start}

    t0 = time.perf_counter()   # LOOCV over the number of components (Figs. 5 and 8)
    n_components, rule, lo = select_components(cfg, demos)
    scores = lo.summary() if lo is not None else {}
    timings["loocv_s"] = time.perf_counter() - t0
    log(f"components: {n_components} ({rule})")

    t0 = time.perf_counter()   # the two models, same data, same noise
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

    t0 = time.perf_counter()   # evaluation on new test demonstrations, executed in simulation
    test_ds, test_demos, test_path = load_demos(cfg, "test", cfg.model.layout)
    log(f"test demonstrations: {len(test_demos)} from {test_path}")
    ev = evaluate(cfg, models, demos, train_ds.labels, test_ds, test_demos, log)
    timings["evaluate_s"] = time.perf_counter() - t0

    results = {
        "experiment": cfg.experiment, "n_components": n_components, "n_components_rule": rule,
        "recognition_rate": ev["table"]["tacpromp"]["recognition_rate"],
        "loocv": {"n_components": sorted(scores),
                  "rmse_mean": [scores[n][0] for n in sorted(scores)],
                  "rmse_std": [scores[n][1] for n in sorted(scores)]},
        "table": ev["table"], "scored": ev["scored"], "per_demo": ev["per_demo"],
        "component_interactions": {str(k): v for k, v in ev["component_interactions"].items()},
        "n_train": len(demos), "train_dataset": str(train_path), "test_dataset": str(test_path),
        "paper": OmegaConf.to_container(cfg.paper) if cfg.paper is not None else None,
        "timings_s": timings,
    }
    writers = {name: lg.experiment for name, lg in loggers.items() if lg is not None}
    if cfg.eval.figures:
        t0 = time.perf_counter()
        make_figures(models, demos, lo, n_components, run_dir, writers.get("tacpromp"))
        timings["figures_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start
    md = write_results(results, run_dir, writers.values())
    log(md)
    log(f"wrote {run_dir / 'results.json'} and results.md ({timings['total_s']:.0f} s)")
    return results
