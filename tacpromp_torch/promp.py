"""A single Tactile ProMP (section II-C): one Gaussian over the stacked weight vector."""
from __future__ import annotations

from typing import Mapping

from .mixture import TacProMPMixture


class TacProMP(TacProMPMixture):
    """One Gaussian N(mu_w, Sigma_w) over joint tactile / hand / arm weights (eqs. 3-7).

    Takes the arguments of :class:`TacProMPMixture` except ``n_components``; it is the
    one-component case, fit in closed form: mu_w is the mean of the demos' weights and Sigma_w
    their sample covariance plus ``reg * I``.
    """

    def __init__(self, layout: Mapping[str, int] | None = None,
                 noise: Mapping[str, float] | None = None, **kwargs):
        if "n_components" in kwargs:
            raise TypeError("TacProMP has one component; use TacProMPMixture for more")
        super().__init__(1, layout, noise, **kwargs)
