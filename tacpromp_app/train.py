"""One experiment end to end: simulated demonstrations (cached) or a user's own -> LOOCV over
the number of components -> Lightning EM fits of the mixture (TacProMPs) and of the single
primitive (ProMPs) -> checkpoints -> evaluation on new test demonstrations, executed in
simulation or scored as predicted (a user's data without test demos: the LOOCV is the score)
-> results.json, results.md, figures, TensorBoard.
"""
from __future__ import annotations

import math
import time
import zipfile
from pathlib import Path

import torch
from hydra.utils import instantiate
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch.callbacks import Checkpoint
from omegaconf import DictConfig, OmegaConf

from tacpromp_torch import TacProMPMixture
from tacpromp_torch.checkpoint import atomic_write, load_checkpoint, save_model
from tacpromp_torch.lightning import DemoDataModule, EMModule
from tacpromp_torch.selection import loocv

from .config import (LOOCV_RULES, ConfigError, build_model, checkpoint_config,
                     config_differences, model_kwargs, run_directory, validate)
from .console import Console
from .datasets import check_user_datasets, load_demos
from .evaluation import evaluate
from .report import console_table, log_em_curve, log_hparams, make_figures, write_results


MODELS = {"tacpromp": "TacProMPs", "promp": "ProMPs", "tacpromp_context": "TacProMPs + context"}


def choose_components(scores: dict[int, tuple[float, float]], tolerance: float,
                      rule: str = "relative", n_held_out: int | None = None) -> int:
    """The smallest n whose LOOCV score (mean over the held-out demos) is close enough to the
    best over the candidates: ``rule="relative"``, within ``tolerance`` of it (best * (1 +
    tolerance)); ``"one_se"``, within one standard error of it (the one-standard-error rule,
    Hastie, Tibshirani and Friedman, *The Elements of Statistical Learning*, 2nd ed., 7.10:
    the best candidate's standard deviation over its ``n_held_out`` held-out demos / sqrt of
    their number)."""
    best_n = min(scores, key=lambda n: (scores[n][0], n))
    best, std = scores[best_n]
    if rule == "relative":
        limit = best * (1 + tolerance)
    elif rule == "one_se":
        if not n_held_out or n_held_out < 2:
            raise ValueError("the one-standard-error rule needs the number of held-out demos "
                             "(>= 2)")
        limit = best + std / math.sqrt(n_held_out)
    else:
        raise ValueError(f"rule must be one of {LOOCV_RULES}, got {rule!r}")
    return min(n for n, (m, _) in scores.items() if m <= limit)


def rule_words(cfg: DictConfig) -> str:
    """How ``eval.loocv`` chose, in words (results.json's ``n_components_rule``)."""
    what = "RMSE" if cfg.eval.loocv.score == "trajectory" else "grasp error"
    if cfg.eval.loocv.rule == "one_se":
        return f"LOOCV, smallest n within one standard error of the best {what}"
    return f"LOOCV, smallest n within {100 * cfg.eval.loocv.tolerance:g}% of the best {what}"


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint writer, made atomic: a checkpoint is written beside its place and
    moved there, so a kill while it is written leaves the previous one (conf/trainer/)."""

    def save_checkpoint(self, checkpoint, path, storage_options=None) -> None:
        write = super().save_checkpoint
        atomic_write(path, lambda tmp: write(checkpoint, tmp, storage_options))


class IterationCheckpoint(Checkpoint):
    """``dirpath/last.ckpt`` after every ``every_n_epochs`` EM iterations (one epoch each) and
    after the last, replacing the one before. (Lightning's ModelCheckpoint counts optimizer
    steps, which an EM fit has none of: it saves only at the end.) A Checkpoint callback runs
    after the module's epoch end, so the file holds the state after that iteration's M-step."""

    def __init__(self, dirpath: str | None = None, every_n_epochs: int = 1):
        if not isinstance(every_n_epochs, int) or every_n_epochs < 1:
            raise ValueError(f"every_n_epochs must be an int >= 1, got {every_n_epochs!r}")
        self.dirpath, self.every_n_epochs = dirpath, every_n_epochs

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        epoch = trainer.current_epoch + 1
        if self.dirpath and (epoch % self.every_n_epochs == 0 or trainer.should_stop
                             or epoch >= trainer.max_epochs):
            trainer.save_checkpoint(str(Path(self.dirpath) / "last.ckpt"))


def readable(path: Path) -> bool:
    """Whether ``path`` is a whole checkpoint file (a torch zip archive with its directory)."""
    try:
        with zipfile.ZipFile(path) as z:
            return z.testzip() is None
    except (OSError, zipfile.BadZipFile):
        return False


def fit(cfg: DictConfig, model: TacProMPMixture, demos, run_dir: Path, name: str, say: list):
    """Fit through the configured Lightning Trainer (``cfg.trainer``, ``cfg.logger``,
    ``cfg.callbacks``): TensorBoard logs and a Lightning checkpoint after every EM iteration
    (``run_dir/checkpoints/em-<name>/last.ckpt``, conf/callbacks/) that ``resume=true``
    continues from; an unreadable one (a run killed while writing it, before writes were
    atomic) is refitted, and ``say`` gets a word about it. Returns the fitted model and the
    logger."""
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
    start = None
    if cfg.resume and last.is_file():
        if readable(last):
            start = str(last)
            say.append(f"{MODELS[name]} resumed from {last.relative_to(run_dir)}")
        else:
            say.append(f"{MODELS[name]}: {last.relative_to(run_dir)} unreadable, fitted anew")
    module = EMModule(model)
    trainer.fit(module, datamodule=DemoDataModule(demos, cfg.data.batch_size), ckpt_path=start)
    return module.model, trainer.logger


def fit_context(cfg: DictConfig, model: TacProMPMixture, demos, train_ds) -> TacProMPMixture:
    """The context model fitted on ``demos`` with each demo's measured context (the arrays
    ``context_<group>`` of ``train_ds``), by the model's own EM (not through Lightning, whose
    data module carries trajectories only)."""
    from .evaluation import dataset_context
    context = dataset_context(model, train_ds)
    return model.fit(demos, context=context)


def checkpoint_extra(cfg: DictConfig, name: str, model: TacProMPMixture, demos, train_ds,
                     train_path) -> dict:
    """What a model's checkpoint carries besides the model: the run's experiment, arm kind,
    layout, data and config, and the grasp postures ``infer.py`` executes with under
    ``eval.posture_prior`` (:func:`~tacpromp_app.evaluation.checkpoint_postures`; absent where
    the training demos recorded no arm joints)."""
    from .evaluation import checkpoint_postures, dataset_context
    extra = {"experiment": cfg.experiment, "arm": cfg.data.arm,
             "layout": dict(cfg.model.layout), "n_demos": len(demos),
             "dataset": str(train_path), "config": checkpoint_config(cfg)}
    postures = checkpoint_postures(model, demos, train_ds.labels, train_ds,
                                   by_interaction=name != "promp",
                                   context=dataset_context(model, train_ds))
    if postures is not None:
        extra["grasp_postures"] = postures
    return extra


def check_resume(cfg: DictConfig, run_dir: Path) -> None:
    """``resume=true`` continues the run in ``run_dir`` only with the config its checkpoints
    were made with: a value of :data:`~tacpromp_app.config.CHECKPOINT_KEYS` that differs from
    ``run_dir/config.yaml`` or from a fitted model's own record raises :class:`ConfigError`
    naming the keys (nothing in ``run_dir`` is touched)."""
    now = checkpoint_config(cfg)
    saved = run_dir / "config.yaml"
    sources = []
    if saved.is_file():
        try:
            sources.append((saved, checkpoint_config(OmegaConf.to_container(
                OmegaConf.load(saved), resolve=True))))
        except Exception as e:  # noqa: BLE001 -- any unreadable YAML is the same refusal
            raise ConfigError(f"resume=true: {saved} cannot be read ({type(e).__name__}); "
                              f"use a new run_dir or resume=false") from None
    for name in MODELS:
        ckpt = run_dir / f"{name}.ckpt"
        if ckpt.is_file():
            recorded = read_checkpoint(ckpt)[1].get("config")
            if recorded is not None:
                sources.append((ckpt, recorded))
    for where, old in sources:
        diff = config_differences(old, now)
        if diff:
            raise ConfigError(
                f"resume=true, but {where} was made with another config: {'; '.join(diff)}. "
                f"Resume with the same values, use a new run_dir, or resume=false to fit anew")


def read_checkpoint(path: Path):
    """``load_checkpoint(path)``; whatever is wrong with the file raises one ValueError naming
    it (a missing file: FileNotFoundError)."""
    try:
        return load_checkpoint(path)
    except (FileNotFoundError, ValueError):
        raise
    except (OSError, RuntimeError, TypeError, KeyError, AttributeError, IndexError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise ValueError(f"{path} is not a usable checkpoint: {type(e).__name__}: {first}") \
            from None


def select_components(cfg: DictConfig, demos):
    """(n_components, the rule that gave it, LOOCV result or None)."""
    n_cfg, lo = cfg.model.n_components, None
    if cfg.eval.loocv.enabled or n_cfg == "auto":
        top = min(cfg.eval.loocv.max_components, len(demos) - 1)
        kw = model_kwargs(cfg)
        # the folds are N fits per candidate: fewer EM restarts than the final fit's
        kw["n_init"] = min(kw["n_init"], cfg.eval.loocv.n_init)
        lo = loocv(demos, range(1, top + 1), progress=cfg.progress_bar,
                   method=cfg.eval.loocv.method, workers=int(cfg.eval.loocv.get("workers") or 1),
                   **kw)
    if n_cfg == "auto":
        score = cfg.eval.loocv.score
        n = choose_components(lo.summary(score), cfg.eval.loocv.tolerance, cfg.eval.loocv.rule,
                              len(demos))
        rule = rule_words(cfg)
    else:
        n, rule = int(n_cfg), "given"
    if n > len(demos):
        raise ConfigError(f"model.n_components={n} but only {len(demos)} demos")
    return n, rule, lo


def train(cfg: DictConfig) -> dict:
    """Run one experiment; returns the results dict (also written to run_dir/results.json).

    The console shows a header, one line per stage with its time, progress bars, the results
    table and where everything was written; the resolved config and the detail (per-demo lines,
    PyBullet's and Lightning's messages) go to run_dir/config.yaml and run_dir/train.log
    (``verbose=true`` prints them too)."""
    cfg = validate(cfg)
    run_dir = run_directory(cfg)
    check_user_datasets(cfg)       # every input checked before anything is written
    if cfg.resume:
        check_resume(cfg, run_dir)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    run_dir.mkdir(parents=True, exist_ok=True)
    with Console(run_dir / "train.log", cfg.verbose, cfg.progress_bar) as con:
        con.line(f"TacProMPs experiment: {cfg.experiment}")
        con.line(f"run dir: {run_dir}")
        return experiment(cfg, run_dir, con)


def start_run(cfg: DictConfig, run_dir: Path, con: Console) -> None:
    """Once the inputs are read: the resolved config to ``run_dir/config.yaml`` (and the log);
    a fresh run (``resume=false``) drops the Lightning checkpoints of an earlier run there, so
    a later ``resume=true`` cannot continue a fit of another config."""
    config = OmegaConf.to_yaml(cfg, resolve=True)
    atomic_write(run_dir / "config.yaml", lambda tmp: Path(tmp).write_text(config))
    con.detail(config)
    if not cfg.resume:
        for name in MODELS:
            (run_dir / "checkpoints" / f"em-{name}" / "last.ckpt").unlink(missing_ok=True)


def experiment(cfg: DictConfig, run_dir: Path, con: Console) -> dict:
    """The stages of :func:`train`: data, components, fit, evaluation, figures, report."""
    t_start = time.perf_counter()
    with con.stage("data") as say, con.shown():
        train_ds, demos, train_path = load_demos(cfg, "train", cfg.model.layout, con.detail)
        test_ds, test_demos, test_path = load_demos(cfg, "test", cfg.model.layout, con.detail)
        say.append(f"{len(demos)} training demos from {train_path}" +
                   (f", {len(test_demos)} test demos" if test_demos is not None else ""))
    start_run(cfg, run_dir, con)
    timings = {"data_s": time.perf_counter() - t_start}

    t0 = time.perf_counter()   # LOOCV over the number of components (Figs. 5 and 8)
    with con.stage("components") as say, con.shown():
        n_components, rule, lo = select_components(cfg, demos)
        say.append(f"{n_components} ({rule})")
    scores = lo.summary() if lo is not None else {}
    grasp = lo.summary("grasp") if lo is not None else {}
    timings["loocv_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()   # the two models, same data, same noise
    models, loggers = {}, {}
    with con.stage("fit") as say:
        for name, n in (("tacpromp", n_components), ("promp", 1)):
            ckpt = run_dir / f"{name}.ckpt"
            if cfg.resume and ckpt.is_file():
                models[name] = read_checkpoint(ckpt)[0]
                say.append(f"{MODELS[name]} reused from {ckpt.name}")
                continue
            models[name], loggers[name] = fit(cfg, build_model(cfg, n), demos, run_dir, name, say)
            save_model(models[name], ckpt, checkpoint_extra(cfg, name, models[name], demos,
                                                            train_ds, train_path))
            k = models[name].n_iter_
            say.append(f"{MODELS[name]} {n} component{'s' * (n > 1)}, "
                       f"{k} EM iteration{'s' * (k != 1)}")
            con.detail(f"{name}: {models[name].n_iter_} EM iterations, log-likelihood "
                       f"{models[name].log_likelihood_:.1f}; checkpoint {ckpt}")
        if cfg.model.get("context"):    # the context model: same demos, noise, components
            name = "tacpromp_context"
            ckpt = run_dir / f"{name}.ckpt"
            if cfg.resume and ckpt.is_file():
                models[name] = read_checkpoint(ckpt)[0]
                say.append(f"{MODELS[name]} reused from {ckpt.name}")
            else:
                models[name] = fit_context(cfg, build_model(cfg, n_components, context=True),
                                           demos, train_ds)
                save_model(models[name], ckpt, checkpoint_extra(cfg, name, models[name], demos,
                                                                train_ds, train_path))
                k = models[name].n_iter_
                say.append(f"{MODELS[name]} ({', '.join(cfg.model.context)}; arm frame "
                           f"{cfg.model.get('arm_frame') or 'world'}), "
                           f"{k} EM iteration{'s' * (k != 1)}")
    timings["fit_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()   # evaluation on new test demonstrations, executed in simulation
    with con.stage("evaluate") as say:
        if test_demos is None:
            ev = {"table": None, "per_demo": [], "component_interactions": {},
                  "scored": "LOOCV only (no test demonstrations: data.test_path not given)"}
            say.append("no test demos (data.test_path not given): LOOCV only")
        else:
            ev = evaluate(cfg, models, demos, train_ds.labels, test_ds, test_demos, con,
                          train_ds=train_ds)
            say.append(f"{len(test_demos)} test demos from {test_path}, {ev['scored']}")
    timings["evaluate_s"] = time.perf_counter() - t0

    results = {
        "experiment": cfg.experiment, "n_components": n_components, "n_components_rule": rule,
        "recognition_rate": (ev["table"].get("tacpromp") or {}).get("recognition_rate")
        if ev["table"] else None,
        "loocv": {"n_components": sorted(scores),
                  "rmse_mean": [scores[n][0] for n in sorted(scores)],
                  "rmse_std": [scores[n][1] for n in sorted(scores)],
                  "grasp_mean": [grasp[n][0] for n in sorted(grasp)],
                  "grasp_std": [grasp[n][1] for n in sorted(grasp)],
                  "score": cfg.eval.loocv.score},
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
                                   writers.get("tacpromp"),
                                   chosen_by=(cfg.eval.loocv.score
                                              if cfg.model.n_components == "auto" else "given"))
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
