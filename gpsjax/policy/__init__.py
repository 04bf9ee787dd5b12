"""gpsjax.policy: the paper's gated ReLU policy (other networks by config, NETWORKS) and its regression onto the iLQG controllers."""

from gpsjax.policy.fit import (
    PolicyFitConfig,
    draw_samples,
    fit_policy,
    fit_policy_to_controllers,
    init_opt_state,
    make_optimizer,
    regress_policy,
    training_set,
)
from gpsjax.policy.network import (MLP, NETWORKS, GatedReLU, PolicyParams, init_policy, network_of, policy_apply,
                                   policy_linearize)

__all__ = [
    "GatedReLU",
    "MLP",
    "NETWORKS",
    "PolicyFitConfig",
    "PolicyParams",
    "draw_samples",
    "fit_policy",
    "fit_policy_to_controllers",
    "init_opt_state",
    "init_policy",
    "make_optimizer",
    "network_of",
    "policy_apply",
    "policy_linearize",
    "regress_policy",
    "training_set",
]
