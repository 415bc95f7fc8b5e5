"""tacpromp_app.train.choose_components: the LOOCV rules that pick the number of components,
against the rules computed by hand (numpy) on per-demo errors."""
import numpy as np
import pytest

from tacpromp_app.train import choose_components


def _scores(errors: dict) -> dict:
    # as LOOCVResult.summary: mean and (unbiased) standard deviation over the held-out demos
    return {n: (float(np.mean(e)), float(np.std(e, ddof=1))) for n, e in errors.items()}


def test_the_rules_on_a_noisy_flat_curve():
    """A curve that drops to n = 3 and then wanders within its noise (as the hardness seed-13
    grasp curve did): the relative rule takes the noise's minimum, the one-standard-error rule
    the first n within one standard error of the best."""
    rng = np.random.default_rng(0)
    n_demos = 60
    means = {1: 0.32, 2: 0.27, 3: 0.206, 4: 0.21, 5: 0.234, 6: 0.226, 7: 0.213, 8: 0.201}
    errors = {n: m + 0.15 * rng.standard_normal(n_demos) for n, m in means.items()}
    errors = {n: e - e.mean() + means[n] for n, e in errors.items()}      # exact means
    scores = _scores(errors)
    best = min(scores, key=lambda n: scores[n][0])
    assert best == 8
    # by hand: relative, 2 %: the first mean <= 0.201 * 1.02 = 0.20502
    assert choose_components(scores, 0.02) == min(n for n in means if means[n] <= 0.201 * 1.02)
    assert choose_components(scores, 0.02) == 8
    # by hand: one standard error of the best's mean over its 60 held-out demos
    se = np.std(errors[8], ddof=1) / np.sqrt(n_demos)
    want = min(n for n in means if means[n] <= 0.201 + se)
    assert choose_components(scores, 0.02, "one_se", n_demos) == want == 3


def test_one_se_takes_the_best_when_the_curve_is_sharp():
    """Errors that shrink by more than their standard error at every step: both rules take
    the best n."""
    scores = {1: (1.0, 0.1), 2: (0.5, 0.1), 3: (0.2, 0.1)}
    assert choose_components(scores, 0.02, "one_se", 100) == 3
    assert choose_components(scores, 0.02) == 3


def test_bad_rules_are_refused():
    scores = {1: (1.0, 0.1), 2: (0.5, 0.1)}
    with pytest.raises(ValueError, match="rule must be one of"):
        choose_components(scores, 0.02, "lowest", 10)
    with pytest.raises(ValueError, match="number of held-out demos"):
        choose_components(scores, 0.02, "one_se")
