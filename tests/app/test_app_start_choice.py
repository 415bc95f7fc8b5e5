"""eval.start_chooses: whether the robot's start state takes part in choosing the component
(eq. 10) in the rows that observe it (tacpromp_app.evaluation.condition_final)."""
import pytest
import torch

from tacpromp_app.evaluation import condition_final
from tacpromp_torch import TacProMPMixture
from tacpromp_torch.synthetic import multimodal_demos

LAYOUT = {"tactile": 15, "hand": 5, "arm": 7}
ARM, HAND, TAC = slice(20, 27), slice(15, 20), slice(0, 15)
# touches blended between interactions and starts of other demos lie outside the training data
pytestmark = pytest.mark.filterwarnings("ignore::tacpromp_torch.mixture.ExtrapolationWarning")


def _model_and_demos(**kw):
    demos, labels, _ = multimodal_demos(8, 3, seed=0)
    model = TacProMPMixture(3, layout=LAYOUT, num_basis=8, num_steps=30, n_init=2, **kw)
    return model, demos, labels


def _resampled(model, demos):
    return model.preprocess(demos)[0]            # (N, T, D) raw units, the model's steps


def _context_model_and_target():
    """A context model fitted on random placements, demo 2's final touch and demo 20's start:
    (model, context (N, 3), s_star, start)."""
    cmodel, demos, _ = _model_and_demos(context={"object": 3})
    ctx = torch.rand(len(demos), 3, generator=torch.Generator().manual_seed(3),
                     dtype=torch.float64)
    cmodel.fit(demos, context={"object": ctx})
    traj = _resampled(cmodel, demos)
    return cmodel, ctx, traj[2, -1, TAC], (traj[20, 0, ARM], traj[20, 0, HAND])


def test_without_start_chooses_the_touch_alone_picks_the_component():
    """start_chooses=False: the component is the touch-only row's for every pairing of a touch
    with a start (also one drawn from another interaction's demo); the motion is still
    conditioned on the start. start_chooses=True: eq. (10) on touch and start together, which
    for some pairings picks another component (so the two settings are not the same rule)."""
    model, demos, labels = _model_and_demos()
    model.fit(demos)
    traj = _resampled(model, demos)
    differ = 0
    # touches of single demos, and blends between two interactions' touches (where the touch
    # alone is ambiguous and a start may tip the choice)
    touches = [traj[i, -1, TAC] for i in range(0, len(demos), 3)] + \
        [a * traj[1, -1, TAC] + (1 - a) * traj[9, -1, TAC] for a in (0.3, 0.4, 0.5, 0.6, 0.7)] + \
        [a * traj[9, -1, TAC] + (1 - a) * traj[17, -1, TAC] for a in (0.3, 0.4, 0.5, 0.6, 0.7)]
    for s_star in touches:
        touch_only = condition_final(model, s_star)
        for j in range(0, len(demos), 5):
            start = (traj[j, 0, ARM], traj[j, 0, HAND])
            post = condition_final(model, s_star, start)
            assert int(post.component) == int(touch_only.component)
            torch.testing.assert_close(post.component_probs, touch_only.component_probs)
            # conditioned on the start: step 0 moves towards it (by at least half the way)
            before = float((touch_only.mean[0, ARM] - start[0]).norm())
            assert float((post.mean[0, ARM] - start[0]).norm()) <= 0.5 * before + 1e-3
            both = condition_final(model, s_star, start, start_chooses=True)
            full = model.condition({"tactile": s_star, "arm": start[0], "hand": start[1]},
                                   at={"tactile": -1, "arm": 0, "hand": 0})
            assert int(both.component) == int(full.component)
            torch.testing.assert_close(both.mean, full.mean)
            differ += int(both.component) != int(post.component)
    assert differ > 0, "no pairing where the start changes the choice: the test shows nothing"


def test_a_model_whose_independent_leaves_the_start_out_is_conditioned_as_it_says():
    """A context model with independent=[object, arm, hand] (the moved experiments') already
    leaves the start out of eq. (10): condition_final passes nothing more (the same posterior
    as the model's own call), with either setting."""
    model, demos, labels = _model_and_demos(context={"object": 3},
                                            independent=["object", "arm", "hand"])
    g = torch.Generator().manual_seed(3)
    ctx = torch.rand(len(demos), 3, generator=g, dtype=torch.float64)
    model.fit(demos, context={"object": ctx})
    traj = _resampled(model, demos)
    s_star, start = traj[2, -1, TAC], (traj[20, 0, ARM], traj[20, 0, HAND])
    own = model.condition({"tactile": s_star, "arm": start[0], "hand": start[1]},
                          at={"tactile": -1, "arm": 0, "hand": 0}, context={"object": ctx[5]})
    for chooses in (False, True):
        post = condition_final(model, s_star, start, {"object": ctx[5]}, start_chooses=chooses)
        assert int(post.component) == int(own.component)
        assert torch.equal(post.mean, own.mean)


def test_localisation_conditions_the_localised_model_on_the_fitted_choice():
    """eval.localisation in a localised row: with a start, the component is the one the fitted
    model's touch chooses (the touch-only row's), and the motion is the localised model's
    posterior on it; without localisation nothing changes; a context model likewise."""
    model, demos, labels = _model_and_demos()
    model.fit(demos)
    traj = _resampled(model, demos)
    loc = model.localised(0.3)
    for i, j in ((1, 4), (9, 20), (17, 2)):
        s_star, start = traj[i, -1, TAC], (traj[j, 0, ARM], traj[j, 0, HAND])
        touch_only = condition_final(model, s_star)
        post = condition_final(model, s_star, start, localisation=0.3)
        assert int(post.component) == int(touch_only.component)
        want = loc.condition({"tactile": s_star, "arm": start[0], "hand": start[1]},
                             at={"tactile": -1, "arm": 0, "hand": 0},
                             component=touch_only.component)
        assert torch.equal(post.mean, want.mean)
        plain = condition_final(model, s_star, start)
        assert not torch.allclose(post.mean, plain.mean)      # the localisation did something
        # touch alone, localised: the touch's component, the localised posterior
        alone = condition_final(model, s_star, localisation=0.3)
        assert int(alone.component) == int(touch_only.component)
        assert torch.equal(alone.mean, loc.condition({"tactile": s_star}, at={"tactile": -1},
                                                     component=touch_only.component).mean)
    cmodel, ctx, s_star, start = _context_model_and_target()
    b = condition_final(cmodel, s_star, start, {"object": ctx[5]})
    own = cmodel.condition({"tactile": s_star, "arm": start[0], "hand": start[1]},
                           at={"tactile": -1, "arm": 0, "hand": 0}, context={"object": ctx[5]},
                           select=["tactile", "object"])
    assert torch.equal(b.mean, own.mean)
    # the context model localised, on the fitted choice
    c = condition_final(cmodel, s_star, start, {"object": ctx[5]}, localisation=0.3)
    assert int(c.component) == int(b.component)
    want = cmodel.localised(0.3).condition(
        {"tactile": s_star, "arm": start[0], "hand": start[1]},
        at={"tactile": -1, "arm": 0, "hand": 0}, context={"object": ctx[5]},
        select=["tactile", "object"], component=b.component)
    assert torch.equal(c.mean, want.mean)
    assert not torch.allclose(c.mean, b.mean)


def test_the_rows_localised_are_those_the_config_names(compose_cfg):
    """row_localisation: eval.localisation in the rows of eval.localised_rows (by default every
    row but the paper's two), None elsewhere, and None for a replayed config without the keys."""
    from omegaconf import OmegaConf

    from tacpromp_app.evaluation import ROWS, row_localisation
    cfg = compose_cfg()
    assert {r for r in ROWS if row_localisation(cfg, r) is not None} == \
        {"tacpromp_start", "tacpromp_context", "tacpromp_context_start"}
    assert row_localisation(cfg, "tacpromp_start") == 0.3
    cfg = compose_cfg("eval.localisation=null")
    assert all(row_localisation(cfg, r) is None for r in ROWS)
    cfg = compose_cfg("eval.localised_rows=[tacpromp_context]", "eval.localisation=0.25")
    assert [r for r in ROWS if row_localisation(cfg, r)] == ["tacpromp_context"]
    old = OmegaConf.create({"eval": {"start_chooses": True}})
    assert row_localisation(old, "tacpromp_start") is None


def _min_jerk_fade(T, share):
    """1 at step 0 falling by minimum jerk to 0 at step round(share (T - 1)), written out."""
    n = round(share * (T - 1))
    s = [min(t / n, 1.0) for t in range(T)]
    return torch.tensor([1 - (10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5) for x in s],
                        dtype=torch.float64)


def test_blend_start_moves_the_motion_to_the_start_as_the_executor_connects_it():
    """blend_start: the offset to the start fades out by minimum jerk over the first
    START_BLEND of the steps (positions, hand, joints by the closed form); step 0 is the start
    (the orientation too, up to the quaternion's sign); after the blend the motion is the mean's."""
    from sim.blend import START_BLEND
    from tacpromp_app.evaluation import blend_start
    from tacpromp_torch.layout import ChannelLayout
    layout = ChannelLayout(LAYOUT)
    g = torch.Generator().manual_seed(0)
    T = 50
    mean = torch.randn(T, 27, generator=g, dtype=torch.float64)
    q = torch.randn(4, dtype=torch.float64, generator=g) + \
        0.05 * torch.randn(T, 4, generator=g, dtype=torch.float64).cumsum(0)   # a smooth turn
    mean[:, 23:27] = q / q.norm(dim=-1, keepdim=True)
    q0 = torch.randn(4, generator=g, dtype=torch.float64)
    start = (torch.cat([torch.randn(3, generator=g, dtype=torch.float64), q0 / q0.norm()]),
             torch.randn(5, generator=g, dtype=torch.float64))
    fade = _min_jerk_fade(T, START_BLEND)[:, None]
    n = round(START_BLEND * (T - 1))
    for kind in ("pose", "joints"):
        out = blend_start(mean, start, layout, kind)
        assert torch.allclose(out[:, HAND], mean[:, HAND] + fade * (start[1] - mean[0, HAND]))
        assert torch.equal(out[:, TAC], mean[:, TAC])
        assert torch.allclose(out[n:, :23], mean[n:, :23])
        # the orientation after the blend: the mean's (a quaternion up to its sign)
        assert torch.allclose((out[n:, 23:] * mean[n:, 23:]).sum(-1).abs(),
                              torch.ones(T - n, dtype=torch.float64))
        if kind == "joints":
            assert torch.allclose(out[:, ARM], mean[:, ARM] + fade * (start[0] - mean[0, ARM]))
            assert torch.allclose(out[n:], mean[n:])
            continue
        pos = mean[:, 20:23] + fade * (start[0][:3] - mean[0, 20:23])
        assert torch.allclose(out[:, 20:23], pos)
        assert torch.isclose(abs(out[0, 23:] @ start[0][3:]), torch.tensor(1.0).double())
        assert torch.allclose(out[:, 23:].norm(dim=-1), torch.ones(T, dtype=torch.float64))


def test_start_model_blend_conditions_as_the_row_without_the_start(compose_cfg):
    """eval.start_model=blend (the default): tacpromp_start's posterior is tacpromp's and
    tacpromp_context_start's is tacpromp_context's (with its localisation), whatever the start;
    condition: the start conditions them (localised)."""
    from tacpromp_app.evaluation import row_posterior
    model, demos, _ = _model_and_demos()
    model.fit(demos)
    traj = _resampled(model, demos)
    s_star, start = traj[3, -1, TAC], (traj[11, 0, ARM], traj[11, 0, HAND])
    blend, cond = compose_cfg(), compose_cfg("eval.start_model=condition")
    assert blend.eval.start_model == "blend"                    # the default
    a = row_posterior(blend, "tacpromp_start", model, s_star, start)
    assert torch.equal(a.mean, row_posterior(blend, "tacpromp", model, s_star).mean)
    assert torch.equal(a.mean, condition_final(model, s_star).mean)
    b = row_posterior(cond, "tacpromp_start", model, s_star, start)
    assert torch.equal(b.mean, condition_final(model, s_star, start, localisation=0.3).mean)
    assert not torch.allclose(a.mean[0], b.mean[0])
    cmodel, ctx, s_star, start = _context_model_and_target()
    c = row_posterior(blend, "tacpromp_context_start", cmodel, s_star, start, {"object": ctx[5]})
    want = condition_final(cmodel, s_star, context={"object": ctx[5]}, localisation=0.3)
    assert torch.equal(c.mean, want.mean)
    assert int(c.component) == int(want.component)
