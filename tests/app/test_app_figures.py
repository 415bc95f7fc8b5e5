"""The figures explain themselves: legends, units on every axis, integer component ticks."""
from __future__ import annotations

import torch

from tacpromp_app import figures


def _legend_texts(fig) -> list[str]:
    return [t.get_text() for legend in fig.legends for t in legend.get_texts()]


def test_loocv_curve_has_integer_ticks_its_unit_and_explains_the_error_bars():
    scores = {n: (1.0 / n, 0.1) for n in range(1, 21)}
    fig = figures.loocv_curve(scores, chosen=3, n_demos=60)
    fig.canvas.draw()
    ax = fig.axes[0]
    assert all(float(t).is_integer() for t in ax.get_xticks())
    assert "rad" in ax.get_ylabel() and "m" in ax.get_ylabel()
    texts = " ".join(_legend_texts(fig))
    assert "error bars" in texts and "1 s.d." in texts and "60 held-out" in texts
    assert "chosen: 3" in texts


def test_loocv_curve_shows_the_grasp_curve_and_which_curve_chose():
    scores = {n: (1.0 / n, 0.1) for n in range(1, 6)}
    grasp = {n: (0.5 / n, 0.05) for n in range(1, 6)}
    fig = figures.loocv_curve(scores, chosen=4, n_demos=60, grasp=grasp, chosen_by="grasp")
    fig.canvas.draw()
    texts = " ".join(_legend_texts(fig))
    assert "grasp error" in texts and "chosen: 4 components (by the grasp error)" in texts
    assert len(fig.axes) == 2 and "grasp error" in fig.axes[1].get_ylabel()
    given = figures.loocv_curve(scores, chosen=2, grasp=grasp, chosen_by="given")
    assert "given: 2 components" in " ".join(_legend_texts(given))


def test_conditioning_names_demos_prior_posterior_and_observed_points():
    T, D = 20, 4
    demos = torch.randn(5, T, D)
    mean, var = torch.zeros(T, D), torch.ones(T, D)
    fig = figures.conditioning(demos, mean, var, mean, var / 2, [0, 1], ["a [mN]", "b [m]"],
                               {0: ([T - 1], [0.5])}, component=2)
    texts = " ".join(_legend_texts(fig))
    for word in ("demonstrations (5)", "prior of component 2", "posterior", "observed"):
        assert word in texts, word
    assert all(ax.get_ylabel() in ("a [mN]", "b [m]") for ax in fig.axes)


def test_loocv_predictions_say_which_lines_are_demonstrated_and_predicted():
    truth = torch.randn(4, 10, 3)
    fig = figures.loocv_predictions(truth, {"ProMPs": truth, "TacProMPs": truth}, 1, "arm x [m]")
    texts = " ".join(_legend_texts(fig))
    assert "demonstrated" in texts and "predicted" in texts
    assert fig.axes[0].get_ylabel() == "arm x [m]"


def test_em_curve_has_a_point_per_iteration():
    fig = figures.em_curve({"TacProMPs": [1.0, 2.0, 2.5], "ProMPs": [0.5]})
    fig.canvas.draw()
    ax = fig.axes[0]
    assert [len(line.get_xdata()) for line in ax.get_lines()] == [3, 1]
    assert all(float(t).is_integer() for t in ax.get_xticks())
