"""The time-varying linear-Gaussian dynamics model shared by the fit and the optimizer."""

from flax import struct
import jax


@struct.dataclass
class LinearGaussianDynamics:
    """x_{t+1} ~ N(F_t [x_t; u_t] + f_t, Sigma_t), x_0 ~ N(x0_mean, x0_cov).

    F: [T, dx, dx+du]; f: [T, dx]; Sigma: [T, dx, dx]; x0_mean: [dx]; x0_cov: [dx, dx].
    status: [] int32, the fit's ``gpsjax.dynamics.niw.STATUS_*`` (None for a model not
    made by the fit). Leading batch axes (conditions, seeds) come from vmap.
    """

    F: jax.Array
    f: jax.Array
    Sigma: jax.Array
    x0_mean: jax.Array
    x0_cov: jax.Array
    status: jax.Array | None = None

    @property
    def dx(self) -> int:
        return self.F.shape[-2]

    @property
    def du(self) -> int:
        return self.F.shape[-1] - self.F.shape[-2]

    @property
    def T(self) -> int:
        return self.F.shape[-3]
