"""gpsjax.dynamics: learned time-varying linear-Gaussian dynamics (paper §3.3)."""

from gpsjax.dynamics.gaussian import component_log_probs, gaussian_log_prob, second_moments, weighted_mean_cov
from gpsjax.dynamics.gmm import GMM, fit_gmm, weighted_standardizer
from gpsjax.dynamics.linear_gaussian import LinearGaussianDynamics
from gpsjax.dynamics.niw import (
    DynamicsConfig,
    NIWPrior,
    condition_on_xu,
    fit_dynamics,
    fit_dynamics_all,
    fit_dynamics_from_gmm,
    fit_gmm_on_points,
    fit_prior_gmm,
    fit_shared_prior,
    niw_posterior,
    prior_log_weights,
    timestep_prior,
    transition_points,
)

__all__ = [
    "GMM",
    "DynamicsConfig",
    "LinearGaussianDynamics",
    "NIWPrior",
    "component_log_probs",
    "condition_on_xu",
    "fit_dynamics",
    "fit_dynamics_all",
    "fit_dynamics_from_gmm",
    "fit_gmm",
    "fit_gmm_on_points",
    "fit_prior_gmm",
    "fit_shared_prior",
    "gaussian_log_prob",
    "niw_posterior",
    "prior_log_weights",
    "second_moments",
    "timestep_prior",
    "transition_points",
    "weighted_mean_cov",
    "weighted_standardizer",
]
