"""The config: one validation place whose errors name the key; configs that build the objects."""
from __future__ import annotations

import pytest
from hydra.utils import instantiate

from tacpromp_app.config import ConfigError, InferConfig, build_model, model_kwargs, validate
from tacpromp_app.train import train
from tacpromp_torch.checkpoint import load_checkpoint


def test_bad_configs_and_files_give_clear_errors(tmp_path, make_cfg):
    with pytest.raises(ValueError, match="n_components"):
        train(make_cfg(tmp_path, "model.n_components=zero"))
    with pytest.raises(ValueError, match="data.arm"):
        train(make_cfg(tmp_path, "data.arm=elbow"))
    with pytest.raises(FileNotFoundError, match="no dataset"):
        train(make_cfg(tmp_path, f"data.path={tmp_path / 'missing'}"))
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        load_checkpoint(bad)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "nope.ckpt")


@pytest.mark.parametrize("override, key", [
    ("seed=abc", "^seed: "), ("+sede=1", "^sede: "), ("data.batch_size=x", "^data.batch_size: "),
    ("eval.execute=maybe", "^eval.execute: "), ("eval.loocv.tolerance=2", "^eval.loocv.tolerance"),
    ("eval.loocv.score=final", "^eval.loocv.score must be one of trajectory, grasp"),
    ("eval.loocv.rule=lowest", "^eval.loocv.rule must be relative or one_se"),
    ("eval.localisation=-0.3", "^eval.localisation must be null or a positive"),
    ("eval.localisation=nan", "^eval.localisation must be null or a positive"),
    ("eval.start_model=both", "^eval.start_model must be one of condition, blend"),
    ("eval.localised_rows=[tacpromp_begin]", "^eval.localised_rows names unknown rows"),
    ("eval.loocv.max_components=0", "^eval.loocv.max_components"),
    ("eval.loocv.n_init=0", "^eval.loocv.n_init must be an int >= 1"),
    ("scene.hand.max_torque=abc", "^scene.hand.max_torque: "),
    ("model.num_basis=0", "^model.num_basis "), ("model.covariance=diag", "^model.covariance "),
    ("model.noise.hand=-1", "^model.noise "), ("model.scale_range=[1,0]", "^model.scale_range "),
    ("threads=0", "^threads "), ("+model.foo=1", "^model.foo: not a key"),
])
def test_a_bad_value_names_its_key(compose_cfg, override, key):
    with pytest.raises(ConfigError, match=key):
        validate(compose_cfg("+exp=hardness", override))


def test_infer_needs_a_checkpoint(compose_cfg):
    with pytest.raises(ConfigError, match="^checkpoint: "):
        validate(compose_cfg("+exp=hardness", config="infer"), InferConfig)


def test_unknown_experiment_names_the_available_ones(compose_cfg):
    from hydra.errors import MissingConfigException
    with pytest.raises(MissingConfigException, match="hardness"):
        compose_cfg("+exp=hardnes")


def test_joint_data_has_no_orientation(compose_cfg):
    cfg = validate(compose_cfg("+exp=hardness", "data.arm=joints"))
    assert model_kwargs(cfg)["orientation"] is None
    assert build_model(cfg, 2).orientation is None
    assert build_model(validate(compose_cfg("+exp=hardness")), 2).orientation == "arm"


def test_paper_numbers_follow_the_scene(compose_cfg):
    assert validate(compose_cfg("+exp=multi_object")).paper.promp.tactile_N is None
    assert validate(compose_cfg("+exp=hardness")).paper.tacpromp.hand_rad == [1.35, 0.58]


def test_trainer_logger_and_callbacks_are_built_from_the_config(compose_cfg, tmp_path):
    import lightning as L
    from lightning.pytorch.callbacks import Checkpoint
    from lightning.pytorch.loggers import TensorBoardLogger
    from tacpromp_app.train import AtomicCheckpointIO, IterationCheckpoint
    cfg = validate(compose_cfg("+exp=hardness", "progress_bar=false"))
    trainer = instantiate(cfg.trainer, max_epochs=3, logger=False)
    assert isinstance(trainer, L.Trainer) and trainer.max_epochs == 3
    assert isinstance(trainer.strategy.checkpoint_io, AtomicCheckpointIO)
    assert isinstance(instantiate(cfg.logger, save_dir=str(tmp_path), version="x"),
                      TensorBoardLogger)
    ckpt = instantiate(cfg.callbacks.model_checkpoint)
    assert isinstance(ckpt, IterationCheckpoint) and isinstance(ckpt, Checkpoint)
    assert ckpt.every_n_epochs == 1


def test_ddp_trainer_uses_the_em_strategy(compose_cfg):
    from tacpromp_torch.lightning import EMDDPStrategy
    cfg = validate(compose_cfg("+exp=hardness", "trainer=ddp"))
    assert cfg.trainer.devices == 2
    assert isinstance(instantiate(cfg.trainer.strategy), EMDDPStrategy)


def test_model_scale_range_sets_the_range_of_eq_13(compose_cfg):
    import torch
    from tacpromp_torch.synthetic import multimodal_demos
    demos = multimodal_demos(3, 3, seed=0)[0]
    small = ["model.num_basis=8", "model.num_steps=30", "model.n_init=1"]
    default = build_model(validate(compose_cfg("+exp=hardness", *small)), 2)
    paper_text = build_model(validate(compose_cfg("+exp=hardness", *small,
                                                  "model.scale_range=[-1.0,1.0]")), 2)
    assert default.scale_range == (0.0, 1.0) and paper_text.scale_range == (-1.0, 1.0)
    for model, (lo, hi) in ((default, (0, 1)), (paper_text, (-1, 1))):
        model.fit(demos)
        tactile = model.preprocess(demos)[1][..., :15]
        assert float(tactile.min()) == pytest.approx(lo) and float(tactile.max()) == pytest.approx(hi)
    # the default is eq. (13) exactly as before the option: (s - min) / (max - min)
    raw = default.preprocess(demos)[0][..., :15]
    lo, hi = raw.amin((0, 1)), raw.amax((0, 1))
    assert torch.equal(default.preprocess(demos)[1][..., :15], (raw - lo) / (hi - lo))


def test_moved_experiments_give_only_the_context_model_their_choice_options(compose_cfg):
    cfg = validate(compose_cfg("+exp=multi_object_moved"))
    kw = model_kwargs(cfg, context=True)
    assert kw["independent"] == ["bottle", "carton", "mug", "bar", "arm", "hand"]
    assert kw["frame_context"] == ["bottle", "carton", "mug", "bar"] and kw["arm_frame"] == "object"
    assert cfg.model.n_components == 12
    plain = model_kwargs(cfg)
    assert not {"independent", "shared_marginal", "context", "arm_frame"} & set(plain)
    hard = validate(compose_cfg("+exp=hardness_moved"))
    model = build_model(hard, 3, context=True)
    assert model.independent == ("toy", "arm", "hand") and model.arm_frame == "start_object"
    assert model.frame_context == "toy" and model.shared_marginal == ()
