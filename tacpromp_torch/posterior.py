"""The result of conditioning a primitive on desired observations (eqs. 6-7, 10)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor


@dataclass
class TrajectoryPosterior:
    """Posterior over trajectories and weights, in raw units (mN, rad, m), batch-first.

    Shapes, with ``*b`` the batch of observations (empty for a single target):
      mean, variance    (*b, T, D)   per-step mean and variance of every channel; the orientation
                                     mean is normalised to a unit quaternion (section III-A.3)
      component         (*b,)        the most probable component d* of eq. (10)
      component_probs   (*b, n_components)  p(d | y*)
      log_marginal      (*b, n_components)  log p(y* | d), eq. (10)
      weights_mean      (*b, P)      posterior mean of the (normalised) weight vector; (*b, P + c)
                                     for a model with context: the standardised context follows
      context_mean      (*b, c)      posterior mean of the context in raw units (None: the model
                                     has no context); equal to an observed context up to its
                                     measurement noise
      mahalanobis       (*b,)        Mahalanobis distance of the observation under component d*'s
                                     predictive N(H mu, H Sigma H^T + Sigma_y*) (None: prior)
      extrapolating     (*b,)        bool: mahalanobis^2 above the chi-square quantile
                                     ``extrapolation_threshold`` (squared) of the observed
                                     dimension: the target lies far outside what the training
                                     demos produced, and the posterior is an extrapolation of the
                                     linear-Gaussian model, not an inference (a warning is issued)
    ``variance`` is that of the mean trajectory Psi w (the weight uncertainty); add the layout's
    noise for the predictive variance of eq. (3).

    The orientation channels: ``mean`` is the model's (linear) mean quaternion Psi w normalised
    to unit length; ``variance`` is the variance of the four quaternion components of Psi w
    *before* that normalisation, in the same (w, x, y, z) coordinates. It is not projected onto
    the unit sphere: to first order the normalised quaternion q / |q| has covariance
    J Sigma_q J^T with J = (I - q_hat q_hat^T) / |q|, which removes the radial part of the spread
    and scales the rest by 1 / |q|^2; near a unit-norm mean (|q| ~ 1, the usual case) the
    tangential variances are those reported. Read it as an uncertainty scale, not as a
    distribution on rotations.

    A model with ``arm_frame="object"`` computes the posterior relative to the blended object
    frame and maps it to the world with the observed context: ``mean`` exactly; ``variance`` of
    the arm as diag(J Sigma J^T) with J the frame's (rotation, quaternion-product) Jacobian,
    i.e. the weight uncertainty with the frame held at the observed pose (the context's own
    measurement noise is not propagated into it); ``weight_covariance()`` and
    ``weights_mean`` stay in the model frame.
    """

    mean: Tensor
    variance: Tensor
    component: Tensor
    component_probs: Tensor
    log_marginal: Tensor
    weights_mean: Tensor
    _weight_covariance: Callable[[], Tensor] | None = None
    _sampler: Callable[[int, torch.Generator | None], Tensor] | None = None
    mahalanobis: Tensor | None = None
    extrapolating: Tensor | None = None
    extrapolation_threshold: float | None = None
    context_mean: Tensor | None = None

    @property
    def stddev(self) -> Tensor:
        return self.variance.sqrt()

    def weight_covariance(self) -> Tensor:
        """Dense posterior weight covariance (*b, P, P) of eq. (7). Large: for inspection."""
        if self._weight_covariance is None:
            raise NotImplementedError("this posterior does not carry a weight covariance")
        return self._weight_covariance()

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Trajectories drawn from the posterior: (n, *b, T, D), raw units."""
        if self._sampler is None:
            raise NotImplementedError("this posterior cannot be sampled")
        return self._sampler(n, generator)
