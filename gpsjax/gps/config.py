"""GPSConfig: the algorithm's settings (the task and the rig are configured apart)."""

from __future__ import annotations

import dataclasses

from gpsjax.config import check_bools, check_choice, check_instances, check_ints, check_numbers
from gpsjax.control.ilqg import ILQGConfig
from gpsjax.dynamics import DynamicsConfig
from gpsjax.policy import NETWORKS, PolicyFitConfig

STEP_RULES = ("kl", "legacy")
# What a run's config means where it lacks these fields: it was made before they existed,
# when the algorithm ran without them (read by scripts that rebuild a GPSConfig from JSON).
ABSENT_FIELDS = {"sample_held": False, "exact_history": False, "dynamics.mean": "posterior",
                 "relative_labels": False, "reject_predicted_worse": False,
                 "policy_fit.sample_dtype": "float64", "policy_fit.step_dtype": "float64",
                 "dynamics.components_from": 0.0, "open_loop_samples": 0}


@dataclasses.dataclass(frozen=True)
class GPSConfig:
    """The algorithm's settings (the task and the rig are configured apart).

    step_rule: how far each iteration moves and what it keeps.
        "legacy" (default): eta_c x / eta_factor after each accepted iteration by
        whether condition c's cost fell, the paper's lam term and inner loop, the whole
        iteration rejected when its summed cost rose (reject_worse; see eta below).
        "kl" (experimental, RESULTS.md; MDGPS, Montgomery & Levine 2016, with the step adjustment of
        Levine & Abbeel 2014 as in cbfinn/gps): on every condition c the iLQG step is
        the one whose trajectory stays within a KL bound eps_c of the policy that
        collected the data, KL = mean_t ||u_t - pi_lin(x_t)||^2 / (2 explore_std^2)
        along the model's predicted trajectory (the KL of two policies with the shared
        covariance explore_std^2; pi_lin: pi_old linearized around the step's expansion
        point, as the eta term's Gauss-Newton cost sees it, so that the KL goes to 0 as
        eta grows whatever the forecast does), the weight eta_c of eta_c ||u - pi_old(x)||^2
        found by bisection in log eta over [eta_min, eta_max]. eps_c = kl_step *
        step_mult_c, and step_mult_c moves by predicted / (2 (predicted - actual))
        (clipped to [0.1, 5]) within [step_mult_min, step_mult_max], where predicted
        is the model's improvement of the task cost along the trajectory and actual
        the measured one: the mean cost over the eval_draws fixed scale-delay draws
        of the new policy against the old one's on the same draws (with reject_worse, against
        the initial policy, which has no eval cost, their costs on the common draw). A step whose model
        was right grows the next; one that was not shrinks it. Meant with inner_steps
        1, lam 0, reject_worse off, eta_min 1e-2, eta_max 1e6 (MDGPS's C- and S-step).
    kl_step: the base bound, per timestep (2: an RMS change of 2 explore_std).
    eval_draws: D, the fixed scale-delay draws on which every iteration evaluates the
        new policy on every condition (reported: the held policy's errors there) (the same keys for the whole run, so that
        iteration compares with iteration); also what "actual" improvement means.
    compare_on_eval: legacy rule: compare new and old policy (reject_worse, the eta
        rule) by their mean cost over the eval draws instead of one common draw: the
        cost expected over the scale's delay, not one draw of it. With sample_held the
        held policy is still rolled out, for the data alone.
    inner_steps: iLQG step + policy fit pairs per iteration (the paper: 10; MDGPS: 1).
    lam: the weight of the paper's policy term lam ||u - pi(x)||^2 (rad/s)^-2, which
        pulls every iLQG step toward the policy as the inner loop refits it (0 with the
        KL rule: the bound to pi_old is the step's only tie).
    eta, eta_min, eta_max, eta_factor: the trust region, per condition: the weight of
        eta_c ||u - pi_old(x)||^2, where pi_old is the policy that collected the
        data (frozen for the iteration). For policies with one shared covariance
        this is the KL divergence to the old policy, MDGPS's step constraint. The
        lam term alone does not bound a step: pi moves with the trajectory over the
        inner steps, so the pair can walk far from where the model was fitted.
        eta_c shrinks by eta_factor after an accepted iteration in which condition c's
        rollout cost fell and grows by eta_factor otherwise (symmetric: near the optimum the
        comparisons are coin flips, and an asymmetric rule ratchets eta_c to its cap,
        where learning stops). Most iterations are still rejected (the policy fit's own
        noise makes a tiny step worse about as often as better), so eta_c spends most
        of a run at eta_max: its value sets the step size late in a run. 1e3 rather
        than 1e4: with 5 seeds on the CPU, 4 rather than 3 had all 10 conditions
        within 10 g by iteration 33 (RESULTS.md; one run each, a small sample). Old and new policy are
        rolled out with the same rig keys (the same scale delay and noise), so the
        comparison measures the policies, not the draw of the delay.
    reject_worse: keep the old policy when the new one's summed cost over all
        conditions (same rig keys; with the KL rule, the eval draws, where the initial policy,
        never evaluated, is compared on the common draw as with compare_on_eval) is higher; the step is retried next iteration
        with the larger eta_c and the new rollouts as extra data. Without it one bad
        step can tip every condition into never pouring, where the local models
        see no flow and give no way back.
    reject_predicted_worse: also keep the old policy when the model's predicted improvement
        of the step, summed over the conditions, is not positive: the step's own model says it
        made things worse, as where the inner loop diverged (iLQG's forecast cost 1e7-1e14).
        On one common draw such a step can still beat the held policy by chance: the two
        seeds of 10 that kept one at iteration 1 (n = 2) ended worst, at 6.7 and 7.8 g, and
        with this at 3.6 and 0.4 g, the other seeds unchanged to the last digit (RESULTS.md).
        In the sane iterations of those runs the predicted improvement was at least 2.
    initial_rollouts: noisy PID rollouts per condition that seed the data.
    pid_noise: their exploration noise (rad/s); clipped with the PID's command by its limit
        (TaskConfig.pid_max_velocity) unless TaskConfig.pid_noise_after_limit.
    samples_per_iteration: noisy policy rollouts per condition and iteration,
        beside the noise-free evaluation rollout (also kept as data).
    explore_std: their exploration noise (rad/s).
    explore_corr: its correlation from one control step to the next, rho in [0, 1): an
        AR(1) process of unit variance per step (gpsjax.gps.problem.history_policy), so the
        KL and the trust region, which read explore_std as the per-step spread, are unchanged.
        0 (the default): independent per step. A command change that persists for about
        1 / (1 - rho) steps moves the angle, and the delayed reading that answers it, further
        than one that does not (for the fit: the rig's answer to the angle seen above the
        delay's spread).
    max_rollouts: rollouts kept per condition; the oldest go first.
    warm_start_prior: start each iteration's EM from the last iteration's mixture (it
        changes little: a sixth of the buffer is new), not from k-means++; with
        DynamicsConfig.em_tol it then stops after a few iterations instead of em_iters.
    network: the policy network, a key of gpsjax.policy.NETWORKS ("gated_relu", the
        paper's; "mlp").
    fit_recent: how many of a condition's newest rollouts the per-timestep NIW fits
        use; the GMM prior is fitted over all that are kept. A time-varying
        linear model is only valid near the trajectory it linearizes; old rollouts
        of other controllers visit other states at the same t and would blur it
        (cbfinn/gps fits the current samples with the prior over a buffer, too).
    fit_held: with fit_held > fit_recent, the NIW fits use all of the held policy's own
        rollouts (with sample_held, those written since it was kept), at least fit_recent and
        at most fit_held: a policy held through several rejected steps is fitted on all its
        data, while one just kept is fitted on its own rollouts only (a fixed larger window,
        fit_recent=20, mixes several policies' rollouts). 0: off. Negative so far: at 20 on the
        wide cup 6 of 10 seeds met issue 12's bar against 7, on the default rig 1.14 against
        0.84 g (RESULTS.md).
    state_trust: the legacy rule's trust region in the states (0: off, the default): iLQG's
        cost also pays eta_c * state_trust * explore_std^2 * sum_i (x_i - mu_t,i)^2 / var_t,i
        along the plan, mu_t and var_t the mean and the spread of the fitted rollouts at t
        (gpsjax.gps.improve.state_inv_var): the model's data. At 1
        a one-sd move of the state costs what a one-explore_std change of the command does. The
        command's trust region does not bound how far the plan's states move, and where the
        flow rises steeply with the angle the model is wrong away from its data. Negative so
        far: it does not stop a frozen seed's candidates being worse than its held policy, and
        around the nominal instead of the data's mean it slowed learning on every rig tried
        (RESULTS.md).
    sample_held: the legacy rule (and the KL rule with reject_worse; without it the KL rule
        keeps every step, and adds the candidate's rollouts only) rolls the held policy out too, noise-free and samples_per_iteration
        noisy rollouts on the candidate's rig keys, and adds to the data only the 1 +
        samples_per_iteration rollouts of the policy it keeps (with compare_on_eval too,
        since 2026-12-17: before, that pair added the candidate's). The next dynamics fit
        (fit_recent newest) then lies around the next iteration's pi_old and nominal.
        Without it (the paper's) a rejected candidate's rollouts are what the next fit
        sees, while iLQG linearizes around the held policy, up to 1 rad of wrist angle
        away: the model's one-step error on new rollouts was 8x its own sd (RESULTS.md;
        on by default since its 10-seed study: the same final error, reached in half the
        iterations; on a long-delay rig 7.5 against 13 g after 30).
    relative_labels: the policy fit's labels at the visited states (the newest
        policy_rollouts rollouts' states, far from the iLQG points where the delay spreads
        the rollouts) are pi_old's own commands there plus the controller's change to
        pi_old's linearization, instead of the linear controller extrapolated there
        (gpsjax.gps.improve.controller_training_points). The controller at a large eta is
        pi_old's linearization around the iLQG points, so its labels ask a nonlinear pi_old
        to become linear wherever the visited states are far from them: a step that the KL
        bound sees as small can move the fitted policy far. With this, a step with no change
        to pi_old's linearization leaves the labels pi_old's commands. Off by default
        (RESULTS.md).
    sample_step_after: A > 0: once a step was kept and the held policy has written A
        iterations' rollouts (the
        iteration that kept it and every rejected one since) the candidate is the
        sample-based step instead of the model-based one (gpsjax.gps.sample_step: PI2 on
        the held policy's own rollouts, the policy regressed onto its commands plus the
        weighted exploration), until a candidate is kept; after a kept sample step the next
        candidate is a sample step too, and after one rejected the model's steps have their
        A - 1 tries again. For a seed whose model-based steps
        keep failing where the local model is wrong (the wide cup's hover at the lip:
        RESULTS.md). The model's guard (reject_predicted_worse) does not apply to it, and
        under the one-draw comparison it is compared with the held policy over the eval
        draws instead (hence only once a step was kept: the initial policy has no eval
        cost). Needs the legacy rule and sample_held (the
        rollouts since held_since must be the held policy's). When on, every iteration
        computes the sample step beside the model's (one more policy fit: under vmap over the
        seeds a branch would compute both anyway) and keeps the one the rule picks.
        0 (the default): off.
    sample_step_h: PI2's sensitivity h: the best rollout at t weighs e^h times the worst.
    exact_history: the dynamics fit models only the newest observation's transition,
        s_{t+1} | [x_t, u_t]; the older copies in x_{t+1} are x_t's shifted, exactly
        (gpsjax.dynamics.niw.expand_history), with no noise. Fitted freely (False, the
        paper's), those 3/4 of the rows are only near the shift after 5 rollouts and their
        errors compound in iLQG's forecasts; the mixture is over 21 dimensions, not 33.
    open_loop_samples: k > 0: k of each policy's samples_per_iteration noisy rollouts (the
        first k) play its noise-free rollout's commands (same condition and iteration) open
        loop with the exploration noise, instead of running the policy closed loop with it;
        0 (the default): none. The noise then moves the
        commands apart from the states, so the dynamics fit can tell the commands' effect
        from the states'. In closed-loop data the command follows the state, and a fit on 40
        such rollouts still had the final error's answer to a command change half right (a
        correlation of 0.46 with the rig's), against 0.90 for 40 open-loop ones (RESULTS.md,
        "iteration 2 against the rig"). A second batch of rollouts an iteration (the noisy
        ones wait for the noise-free ones); the simulator only. Off by default: negative on
        both rigs tried, all 4 of 4 (2 and 0 of 10 seeds at the bar against 10 and 8; the
        model knows the commands better, the policies stall near 3 g) and 1 of 4 (9 and 7 of
        10, worse on the default rig seed by seed): RESULTS.md, "Open-loop exploration".
    """

    history: int = 4
    step_rule: str = "legacy"
    kl_step: float = 2.0
    step_mult_min: float = 0.1
    step_mult_max: float = 10.0
    eval_draws: int = 8
    compare_on_eval: bool = False
    inner_steps: int = 10
    lam: float = 100.0
    eta: float = 100.0
    eta_min: float = 1.0
    eta_max: float = 1e3
    eta_factor: float = 2.0
    reject_worse: bool = True
    reject_predicted_worse: bool = True
    initial_rollouts: int = 5
    pid_noise: float = 0.1
    samples_per_iteration: int = 4
    explore_std: float = 0.05
    explore_corr: float = 0.0
    max_rollouts: int = 30
    warm_start_prior: bool = True
    fit_recent: int = 5
    fit_held: int = 0
    state_trust: float = 0.0
    sample_held: bool = True
    open_loop_samples: int = 0
    exact_history: bool = True
    relative_labels: bool = False
    sample_step_after: int = 0
    sample_step_h: float = 10.0
    policy_rollouts: int = 5
    network: str = "gated_relu"
    dynamics: DynamicsConfig = DynamicsConfig()
    ilqg: ILQGConfig = ILQGConfig()
    policy_fit: PolicyFitConfig = PolicyFitConfig()

    def __post_init__(self):
        check_choice(self, "step_rule", STEP_RULES)
        check_choice(self, "network", NETWORKS)
        check_ints(self, ("history", "inner_steps", "initial_rollouts", "max_rollouts", "fit_recent",
                          "eval_draws"))
        check_numbers(self, ("kl_step", "step_mult_min", "step_mult_max"))
        if not self.step_mult_min <= 1.0 <= self.step_mult_max:
            raise ValueError(f"step_mult_min={self.step_mult_min!r}, step_mult_max={self.step_mult_max!r}: "
                             f"must bracket 1 (the first step is kl_step)")
        check_ints(self, ("samples_per_iteration", "policy_rollouts", "fit_held", "sample_step_after",
                          "open_loop_samples"), lo=0)
        if self.open_loop_samples > self.samples_per_iteration:
            raise ValueError(f"open_loop_samples={self.open_loop_samples!r}: must be at most "
                             f"samples_per_iteration={self.samples_per_iteration} (of each policy's noisy rollouts)")
        check_numbers(self, ("sample_step_h",))
        if self.sample_step_after > 0 and not (self.step_rule == "legacy" and self.sample_held):
            raise ValueError(f"sample_step_after={self.sample_step_after!r}: needs step_rule='legacy' "
                             f"and sample_held=True (got {self.step_rule!r}, {self.sample_held!r}): "
                             f"the rollouts since the held policy was kept must be its own")
        if self.fit_held > self.max_rollouts:
            raise ValueError(f"fit_held={self.fit_held!r}: must be at most max_rollouts="
                             f"{self.max_rollouts} (the rollouts kept)")
        check_numbers(self, ("lam", "pid_noise", "explore_std", "eta", "eta_min", "eta_max", "state_trust"),
                      positive=False)
        if self.state_trust > 0 and self.step_rule != "legacy":
            raise ValueError(f"state_trust={self.state_trust!r}: only the legacy step rule has it "
                             f"(step_rule={self.step_rule!r})")
        check_numbers(self, ("explore_corr",), positive=False)
        if not self.explore_corr < 1.0:
            raise ValueError(f"explore_corr={self.explore_corr!r}: must lie in [0, 1)")
        check_numbers(self, ("eta_factor",))
        check_bools(self, ("reject_worse", "reject_predicted_worse", "warm_start_prior", "compare_on_eval",
                           "sample_held", "exact_history", "relative_labels"))
        check_instances(self, dynamics=DynamicsConfig, ilqg=ILQGConfig,
                        policy_fit=PolicyFitConfig)
        if not self.eta_factor >= 1.0:
            raise ValueError(f"eta_factor={self.eta_factor!r}: must be >= 1")
        if not self.eta_min <= self.eta <= self.eta_max:
            raise ValueError(f"eta={self.eta!r}: must lie in [eta_min, eta_max] = "
                             f"[{self.eta_min}, {self.eta_max}]")
        v = self.policy_rollouts
        top = min(self.fit_recent, self.initial_rollouts + 1)
        if v > top:
            raise ValueError(f"policy_rollouts={v!r}: must be an integer in [0, {top}] "
                             f"(at most fit_recent and the initial rollouts + 1, so that every "
                             f"one is a real rollout from the first iteration on)")
        if self.max_rollouts < self.initial_rollouts + 1:
            raise ValueError(f"max_rollouts={self.max_rollouts!r}: must hold the initial data "
                             f"(initial_rollouts + 1 = {self.initial_rollouts + 1})")


