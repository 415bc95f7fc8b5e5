"""Covariance localisation in phase (tacpromp_torch.localisation, TacProMPMixture.localised) and
conditioning on a given component (condition(component=...)), against closed forms and a dense
numpy reference."""
import math

import numpy as np
import pytest
import torch

from tacpromp_torch import TacProMPMixture
from tacpromp_torch.localisation import gaspari_cohn, phase_taper
from tacpromp_torch.synthetic import multimodal_demos

LAYOUT = {"tactile": 15, "hand": 5, "arm": 7}
TAC, HAND, ARM = slice(0, 15), slice(15, 20), slice(20, 27)
pytestmark = pytest.mark.filterwarnings("ignore::tacpromp_torch.mixture.ExtrapolationWarning")


@pytest.fixture(scope="module")
def fitted():
    demos, labels, _ = multimodal_demos(8, 3, seed=0)
    # a plain arm (no quaternion): every observed value is a linear function of the weights
    model = TacProMPMixture(3, LAYOUT, num_basis=20, num_steps=30, n_init=2, orientation=None,
                            seed=0).fit(demos)
    raw, _ = model.preprocess(demos)
    return model, raw


def _gc_reference(r):
    """Gaspari & Cohn (1999) eq. (4.10), written out per piece, for a float r >= 0."""
    if r <= 1:
        return -r ** 5 / 4 + r ** 4 / 2 + 5 * r ** 3 / 8 - 5 * r ** 2 / 3 + 1
    if r < 2:
        return r ** 5 / 12 - r ** 4 / 2 + 5 * r ** 3 / 8 + 5 * r ** 2 / 3 - 5 * r + 4 - 2 / (3 * r)
    return 0.0


def test_gaspari_cohn_is_the_published_function():
    r = torch.linspace(0, 3, 301, dtype=torch.float64)
    want = torch.tensor([_gc_reference(float(x)) for x in r], dtype=torch.float64)
    torch.testing.assert_close(gaspari_cohn(r), want, rtol=0, atol=1e-14)
    torch.testing.assert_close(gaspari_cohn(-r), want, rtol=0, atol=1e-14)   # even
    assert float(gaspari_cohn(torch.tensor(0.0, dtype=torch.float64))) == 1.0
    assert abs(float(gaspari_cohn(torch.tensor(1.0, dtype=torch.float64))) - 5 / 24) < 1e-15
    # continuous where the pieces meet, non-increasing, zero from 2 on
    for at in (1.0, 2.0):
        lo, hi = gaspari_cohn(torch.tensor([at - 1e-9, at + 1e-9], dtype=torch.float64))
        assert abs(float(lo - hi)) < 1e-8
    assert bool((gaspari_cohn(r).diff() <= 1e-15).all())
    assert bool((gaspari_cohn(r[r >= 2]) == 0).all())


@pytest.mark.parametrize("half_width", [0.05, 0.3, 0.7, 3.0])
def test_the_taper_is_a_correlation_matrix(half_width):
    """Unit diagonal, symmetric, positive semi-definite (so tapered covariances stay positive
    definite), the same for every pair of channels."""
    taper = phase_taper(12, 3, half_width)
    assert taper.shape == (36, 36)
    torch.testing.assert_close(taper.diagonal(), torch.ones(36, dtype=torch.float64))
    torch.testing.assert_close(taper, taper.T)
    assert float(torch.linalg.eigvalsh(taper).min()) > -1e-12
    torch.testing.assert_close(taper[:12, 12:24], taper[:12, :12])


def _dense_reference(model, comp, taper, obs_rows, y, noise):
    """Posterior weight mean and covariance of component ``comp`` under the localised prior
    taper * Sigma, by numpy's solve on the dense matrices (H: rows of the dense Psi)."""
    u = model.factor.numpy()
    p = u.shape[0]
    sigma = u @ model.core[comp].numpy() @ u.T + float(model.sigma2) * (np.eye(p) - u @ u.T)
    sigma = taper * sigma
    mu = model.mean[comp].numpy()
    h = obs_rows
    s = h @ sigma @ h.T + np.diag(noise)
    gain = np.linalg.solve(s, h @ sigma).T
    return mu + gain @ (y - h @ mu), sigma - gain @ h @ sigma


def _psi(model):
    phi = model.basis.numpy()
    d, k = model.num_channels, phi.shape[1]
    psi = np.zeros((phi.shape[0], d, d * k))
    for c in range(d):
        psi[:, c, c * k:(c + 1) * k] = phi
    return psi                                                    # (T, D, P)


def test_localised_posterior_equals_the_dense_reference(fitted):
    """Touch at the end, hand and arm at the start: the localised model's posterior weight mean
    and per-step variance equal dense Gaussian conditioning under taper * Sigma_d."""
    model, raw = fitted
    half = 0.3
    loc = model.localised(half)
    demo = raw[4]
    obs = {"tactile": demo[-1, TAC], "hand": demo[0, HAND], "arm": demo[0, ARM]}
    at = {"tactile": -1, "hand": 0, "arm": 0}
    post = loc.condition(obs, at=at)
    comp = int(post.component)
    psi = _psi(model)
    t_last = model.num_steps - 1
    rows = np.concatenate([psi[t_last, TAC], psi[0, HAND], psi[0, ARM]])
    chans = list(range(15)) + list(range(15, 20)) + list(range(20, 27))
    steps = [t_last] * 15 + [0] * 12
    off, sc = model.offset.numpy(), model.scale.numpy()
    y = np.array([(raw[4, t, c].item() - off[c]) / sc[c] for t, c in zip(steps, chans)])
    noise = model.noise_var.numpy()[chans]
    taper = phase_taper(model.num_basis, model.num_channels, half).numpy()
    mean, cov = _dense_reference(model, comp, taper, rows, y, noise)
    np.testing.assert_allclose(post.weights_mean.numpy(), mean, rtol=1e-9, atol=1e-9)
    var = np.einsum("tdp,pq,tdq->td", psi, cov, psi) * sc ** 2
    np.testing.assert_allclose(post.variance.numpy(), var, rtol=1e-7,
                               atol=1e-9 * np.abs(var).max())
    # the prior variance too (nothing observed)
    prior = loc.condition({})
    mean0, cov0 = model.mean[comp].numpy(), taper * _dense_reference(
        model, comp, np.ones_like(taper), rows[:0], y[:0], noise[:0])[1]
    del mean0
    assert prior.variance.shape == (model.num_steps, model.num_channels)
    var0 = np.einsum("tdp,pq,tdq->td", psi, cov0, psi) * sc ** 2
    torch.testing.assert_close(loc.trajectory_distribution()[1][comp],
                               torch.as_tensor(var0), rtol=1e-9, atol=1e-9 * var0.max())


def test_a_wide_taper_is_no_localisation(fitted):
    """A half-width far beyond the motion's phase leaves every covariance (to 1e-12): the
    posterior is the fitted model's."""
    model, raw = fitted
    demo = raw[10]
    obs = {"tactile": demo[-1, TAC], "hand": demo[0, HAND], "arm": demo[0, ARM]}
    at = {"tactile": -1, "hand": 0, "arm": 0}
    a, b = model.condition(obs, at=at), model.localised(1e6).condition(obs, at=at)
    assert torch.equal(a.component, b.component)
    torch.testing.assert_close(b.component_probs, a.component_probs, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(b.mean, a.mean, rtol=1e-9, atol=1e-9 * float(a.mean.abs().max()))
    torch.testing.assert_close(b.variance, a.variance, rtol=1e-7,
                               atol=1e-9 * float(a.variance.abs().max()))


def test_with_a_short_taper_the_start_no_longer_moves_the_grasp(fitted):
    """Where the basis functions that step 0 and the last step see lie further apart in phase
    than the taper's support (2 half-widths; here 20 basis functions of width 0.05, half-width
    0.2), the weights they read are uncorrelated under the localised prior: the start state
    leaves the final step as the touch alone puts it, while in the fitted model it moves it
    (the start-grasp regression of a covariance fitted on a few demos)."""
    model, raw = fitted
    loc = model.localised(0.2)
    moved = 0.0
    for i in (0, 9, 17):
        s_star, start = raw[i, -1, TAC], (raw[(i + 5) % len(raw), 0, ARM],
                                          raw[(i + 5) % len(raw), 0, HAND])
        obs = {"tactile": s_star, "arm": start[0], "hand": start[1]}
        at = {"tactile": -1, "arm": 0, "hand": 0}
        touch = loc.condition({"tactile": s_star}, at=-1)
        both = loc.condition(obs, at=at, component=touch.component)
        torch.testing.assert_close(both.mean[-1], touch.mean[-1], rtol=1e-8, atol=1e-8)
        # and the start is followed at step 0
        assert float((both.mean[0, ARM] - start[0]).norm()) < \
            0.5 * float((touch.mean[0, ARM] - start[0]).norm()) + 1e-3
        plain_t = model.condition({"tactile": s_star}, at=-1)
        plain = model.condition(obs, at=at, component=plain_t.component)
        moved = max(moved, float((plain.mean[-1] - plain_t.mean[-1]).abs().max()))
    assert moved > 1e-3, "the fitted model's start does not move the grasp: the test shows nothing"


def test_the_localised_copy_is_kept_and_the_model_unchanged(fitted):
    model, raw = fitted
    before = {k: v.clone() for k, v in model.state_dict().items()}
    a = model.localised(0.3)
    assert model.localised(0.3) is a
    assert model.localised(0.25) is not a
    assert a.localisation == 0.3
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k
    # float32 and gradients
    m32 = TacProMPMixture(3, LAYOUT, num_basis=8, num_steps=30, n_init=2, orientation=None,
                          seed=0).fit(raw.float())
    s = raw[3, -1, TAC].float().clone().requires_grad_(True)
    post = m32.localised(0.3).condition({"tactile": s, "hand": raw[3, 0, HAND].float()},
                                        at={"tactile": -1, "hand": 0})
    assert post.mean.dtype == torch.float32
    post.mean[-1, ARM].sum().backward()
    assert s.grad is not None and bool(torch.isfinite(s.grad).all())


@pytest.mark.parametrize("bad", [0, -0.3, math.nan, math.inf, True, "0.3", None])
def test_a_bad_half_width_is_refused(fitted, bad):
    with pytest.raises(ValueError, match="half-width"):
        fitted[0].localised(bad)


def test_localised_needs_a_fitted_model_and_no_shared_marginal(fitted):
    with pytest.raises(RuntimeError, match="not fitted"):
        TacProMPMixture(2, LAYOUT).localised(0.3)
    demos, _, _ = multimodal_demos(6, 2, seed=1)
    ctx = torch.randn(len(demos), 3, dtype=torch.float64,
                      generator=torch.Generator().manual_seed(0))
    model = TacProMPMixture(2, LAYOUT, num_basis=8, num_steps=30, n_init=2, orientation=None,
                            context={"object": 3}, context_noise={"object": [1e-6] * 3},
                            shared_marginal=["object"])
    model.fit(demos, context={"object": ctx})
    with pytest.raises(ValueError, match="shared_marginal"):
        model.localised(0.3)
    with pytest.raises(ValueError, match="context_phase"):
        fitted[0].localised(0.3, context_phase=1.5)


@pytest.mark.parametrize("frame", ["world", "object"])
def test_a_context_model_localises_its_context_at_the_grasp(frame):
    """Context values sit at ``context_phase`` in the taper: a wide taper is the fitted model
    (also in the object frame); a short one at phase 1 leaves the start of the motion as the
    prior has it whatever the context (nothing observed near it), and moves the end."""
    demos, labels, _ = multimodal_demos(8, 3, seed=2)
    g = torch.Generator().manual_seed(1)
    ctx = torch.cat([0.05 * torch.randn(len(demos), 2, generator=g, dtype=torch.float64),
                     0.2 * torch.randn(len(demos), 1, generator=g, dtype=torch.float64)], 1)
    kw = dict(arm_frame="object", frame_context="object") if frame == "object" else {}
    model = TacProMPMixture(3, LAYOUT, num_basis=20, num_steps=30, n_init=2, seed=0,
                            context={"object": 3}, context_noise={"object": [1e-6] * 3},
                            **kw).fit(demos, context={"object": ctx})
    raw, _ = model.preprocess(demos, context={"object": ctx})
    s = raw[[0, 9, 17], -1, TAC]
    c = ctx[[0, 9, 17]]
    a = model.condition({"tactile": s}, context={"object": c})
    b = model.localised(1e6).condition({"tactile": s}, context={"object": c})
    torch.testing.assert_close(b.mean, a.mean, rtol=1e-8, atol=1e-8 * float(a.mean.abs().max()))
    torch.testing.assert_close(b.variance, a.variance, rtol=1e-6,
                               atol=1e-8 * float(a.variance.abs().max()))
    if frame == "world":
        loc = model.localised(0.2)
        one = loc.condition({"tactile": s}, context={"object": c}, component=a.component)
        other = loc.condition({"tactile": s}, context={"object": c + 0.05},
                              component=a.component)
        torch.testing.assert_close(one.mean[:, 0], other.mean[:, 0], rtol=1e-9, atol=1e-9)
        assert float((one.mean[:, -1] - other.mean[:, -1]).abs().max()) > 1e-6


def test_conditioning_on_a_given_component(fitted):
    """component=d conditions component d: the posterior d* gives when it is the choice, and
    for another d the dense reference of that component; the probabilities stay."""
    model, raw = fitted
    s = raw[[0, 9, 17], -1, TAC]                                     # one demo per interaction
    free = model.condition({"tactile": s}, at=-1)
    same = model.condition({"tactile": s}, at=-1, component=free.component)
    torch.testing.assert_close(same.mean, free.mean)
    torch.testing.assert_close(same.variance, free.variance)
    other = (free.component + 1) % model.n_components
    forced = model.condition({"tactile": s}, at=-1, component=other)
    torch.testing.assert_close(forced.component_probs, free.component_probs)
    assert torch.equal(forced.component, other)
    psi = _psi(model)
    rows = psi[-1, TAC]
    off, sc = model.offset.numpy()[TAC], model.scale.numpy()[TAC]
    noise = model.noise_var.numpy()[TAC]
    ones = np.ones((model.num_weights, model.num_weights))
    for i in range(3):
        y = (s[i].numpy() - off) / sc
        mean, _ = _dense_reference(model, int(other[i]), ones, rows, y, noise)
        np.testing.assert_allclose(forced.weights_mean[i].numpy(), mean, rtol=1e-9, atol=1e-9)
    one = model.condition({"tactile": s[0]}, at=-1, component=2)
    assert int(one.component) == 2
    # conditioned further, the posterior keeps the given component
    more = one.condition({"hand": raw[0, 0, HAND]}, at=0)
    assert int(more.component) == 2
    torch.testing.assert_close(more.mean, model.condition(
        {"tactile": s[0], "hand": raw[0, 0, HAND]}, at={"tactile": -1, "hand": 0},
        component=2).mean)


@pytest.mark.parametrize("bad, words", [(3, "not one of"), (-1, "not one of"),
                                        (1.0, "tensor of ints"), (torch.tensor([0, 1]), "shape")])
def test_a_bad_component_is_refused(fitted, bad, words):
    model, raw = fitted
    with pytest.raises(ValueError, match=words):
        model.condition({"tactile": raw[:3, -1, TAC]}, at=-1, component=bad)
    with pytest.raises(ValueError, match="mixture=True"):
        model.condition({"tactile": raw[0, -1, TAC]}, at=-1, component=0, mixture=True)


def test_a_localised_copy_too_large_for_memory_is_refused(fitted, monkeypatch):
    """The dense copy's size is checked before anything is formed (a taxel skin of 300
    channels x 50 basis functions would need 1.8 GB per component)."""
    import tacpromp_torch.mixture as mixture
    model = fitted[0]
    need = model.n_components * model.num_weights ** 2 * 8
    monkeypatch.setattr(mixture, "LOCALISED_MAX_BYTES", need - 1)
    with pytest.raises(ValueError, match=r"dense .* covariances .*GiB.*LOCALISED_MAX_BYTES"):
        model.localised(0.41)
    monkeypatch.setattr(mixture, "LOCALISED_MAX_BYTES", need)
    assert model.localised(0.41).core.shape == (3, model.num_weights, model.num_weights)
