r"""Uncertain target models: the distribution, seeded samples, and the paper's conservative model.

A sampled target $k$ is a rigid body with mass $m_k$, inertia ${}^tI_k$ about its own centre of
mass (target frame, products of inertia included) and a centre of mass displaced by ${}^tc_k$
from the nominal one.  The planned trajectory always describes the *nominal* centre of mass, a
point fixed in the target (the grasp points are fixed in it too), so a displaced centre of mass
is the issue's "centre-of-mass offset of the grasp": the grasp vectors seen from the true
centre of mass are ${}^tr_{ek} - {}^tc_k$.

The distribution (`Uncertainty`, all kdto's choices; the issue asks for "10-30 %"):

- $m_k = m_0 (1 + \epsilon_m \xi)$, $\xi \sim U(-1, 1)$;
- ${}^tI_k = Q_k\,\mathrm{diag}(\lambda_{0,i}(1 + \epsilon_I \xi_i))\,Q_k^T$, $\lambda_0$ the
  nominal principal moments, $Q_k$ the nominal principal axes turned by a rotation of uniform
  random axis and angle $U(0, \theta_{max})$: the products of inertia are unknown too, and
  every sample is a physical inertia (positive, triangle inequality kept for
  $\epsilon_I < 1/3$ on a nominally symmetric body);
- ${}^tc_k$ uniform in a ball of radius $c_{max}$.

`Uncertainty.level(u)` is the one-number form the CLI takes: $\epsilon_m = \epsilon_I = u$,
$\theta_{max} = u/2$ rad, $c_{max} = u/10$ m (20 %: 0.1 rad of axis error, 2 cm of
centre-of-mass error on the 0.3 m target of the MJCF file).

Samples come from `numpy.random.default_rng(seed)`: the same seed gives the same samples on
every machine and JAX version.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from kdto.detumble.target import TargetParams

__all__ = [
    "Uncertainty",
    "TargetSamples",
    "sample_targets",
    "nominal_samples",
    "conservative_target",
    "principal_frame",
]


class Uncertainty(eqx.Module):
    """The target-model distribution of the module docstring (static numbers).

    - `mass`, `inertia`: relative half-widths $\\epsilon_m, \\epsilon_I$ in [0, 1).
    - `axes`: $\\theta_{max}$ (rad) of the principal-axis error, in [0, pi].
    - `com`: $c_{max}$ (m), the radius of the centre-of-mass offset.
    """

    mass: float = eqx.field(static=True, default=0.2)
    inertia: float = eqx.field(static=True, default=0.2)
    axes: float = eqx.field(static=True, default=0.1)
    com: float = eqx.field(static=True, default=0.02)

    def __check_init__(self):
        for name in ("mass", "inertia"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v < 1):
                raise ValueError(f"uncertainty '{name}' must be a number in [0, 1); got {v!r}")
        if not (isinstance(self.axes, (int, float)) and 0 <= self.axes <= math.pi):
            raise ValueError(f"uncertainty 'axes' must be in [0, pi] rad; got {self.axes!r}")
        if not (isinstance(self.com, (int, float)) and math.isfinite(self.com) and self.com >= 0):
            raise ValueError(f"uncertainty 'com' must be a finite number >= 0 m; got {self.com!r}")

    @classmethod
    def level(cls, u: float) -> Uncertainty:
        """The one-number form: mass and inertia +-u, axes u/2 rad, centre of mass u/10 m."""
        if not (isinstance(u, (int, float)) and math.isfinite(u) and 0 <= u < 1):
            raise ValueError(f"uncertainty must be a number in [0, 1); got {u!r}")
        return cls(mass=float(u), inertia=float(u), axes=0.5 * float(u), com=0.1 * float(u))

    def as_dict(self) -> dict:
        return {"mass": self.mass, "inertia": self.inertia, "axes_rad": self.axes,
                "com_m": self.com}  # fmt: skip


class TargetSamples(eqx.Module):
    """K target models (a pytree of stacked arrays; `vmap` over the leading axis).

    - `mass` (K,): kg.  `inertia` (K, 3, 3): about each sample's own centre of mass, target
      frame, kg m^2.  `com` (K, 3): centre-of-mass offset from the nominal one, target frame, m.
    """

    mass: Float[Array, " K"]
    inertia: Float[Array, "K 3 3"]
    com: Float[Array, "K 3"]

    @property
    def size(self) -> int:
        return int(self.mass.shape[0])

    def __getitem__(self, i):
        return TargetSamples(self.mass[i], self.inertia[i], self.com[i])


def _check_int(name, v, lo):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"'{name}' must be an integer >= {lo}; got {v!r}")


def principal_frame(I) -> tuple[np.ndarray, np.ndarray]:
    """(moments (3,), axes (3, 3) with det +1, columns the principal axes) of an inertia."""
    lam, Q = np.linalg.eigh(np.asarray(I, dtype=float))
    if np.linalg.det(Q) < 0:
        Q[:, 2] = -Q[:, 2]
    return lam, Q


def _rotation(axis, angle):
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def check_samples(samples: TargetSamples) -> None:
    """A `ValueError` naming the field for a malformed sample set (before any compile)."""
    m = np.asarray(samples.mass, dtype=float)
    I = np.asarray(samples.inertia, dtype=float)
    c = np.asarray(samples.com, dtype=float)
    if m.ndim != 1 or m.shape[0] < 1:
        raise ValueError(f"target samples 'mass' must have shape (K,) with K >= 1; got {m.shape}")
    K = m.shape[0]
    if I.shape != (K, 3, 3):
        raise ValueError(f"target samples 'inertia' must have shape ({K}, 3, 3); got {I.shape}")
    if c.shape != (K, 3):
        raise ValueError(f"target samples 'com' must have shape ({K}, 3); got {c.shape}")
    for name, a in (("mass", m), ("inertia", I), ("com", c)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"target samples '{name}' must be finite")
    if np.any(m <= 0):
        raise ValueError(f"target samples 'mass' must be positive; got min {m.min()}")
    if np.any(np.abs(I - np.swapaxes(I, 1, 2)) > 1e-9 * np.abs(I).max()):
        raise ValueError("target samples 'inertia' must be symmetric")
    if np.any(np.linalg.eigvalsh(I) <= 0):
        raise ValueError("target samples 'inertia' must be positive definite")


def nominal_samples(nominal: TargetParams, K: int = 1) -> TargetSamples:
    """K copies of the nominal model (K = 1: the robust problem is the nominal one)."""
    _check_int("K", K, 1)
    dt = nominal.mass.dtype
    return TargetSamples(
        jnp.full((K,), nominal.mass, dt),
        jnp.broadcast_to(nominal.inertia, (K, 3, 3)).astype(dt),
        jnp.zeros((K, 3), dt),
    )


def sample_targets(
    nominal: TargetParams,
    K: int,
    uncertainty: Uncertainty | float = 0.2,
    seed: int = 0,
    *,
    include_nominal: bool = True,
) -> TargetSamples:
    """K target models drawn from the distribution of the module docstring.

    **Arguments:**

    - `nominal`: the planner's target (`TargetParams`); its inertia's eigen-decomposition gives
      the principal moments and axes that the samples perturb.
    - `K`: number of models (>= 1); `uncertainty`: an `Uncertainty` or a level (`Uncertainty.level`).
    - `seed`: of `numpy.random.default_rng` (reproducible everywhere).
    - `include_nominal`: the first sample is the nominal model itself (then K = 1 is the nominal
      problem exactly, and the robust cost contains the nominal one); the others are drawn.

    **Returns:** `TargetSamples` of the nominal's dtype.
    """
    _check_int("K", K, 1)
    _check_int("seed", seed, 0)
    if not isinstance(uncertainty, Uncertainty):
        uncertainty = Uncertainty.level(uncertainty)
    u = uncertainty
    rng = np.random.default_rng(seed)
    m0 = float(nominal.mass)
    lam0, Q0 = principal_frame(nominal.inertia)
    ms, Is, cs = [], [], []
    for k in range(K):
        if include_nominal and k == 0:
            ms.append(m0)
            Is.append(np.asarray(nominal.inertia, dtype=float))
            cs.append(np.zeros(3))
            continue
        m = m0 * (1 + u.mass * rng.uniform(-1, 1))
        lam = lam0 * (1 + u.inertia * rng.uniform(-1, 1, 3))
        axis = rng.normal(size=3)
        Q = _rotation(axis, u.axes * rng.uniform(0, 1)) @ Q0
        I = Q @ np.diag(lam) @ Q.T
        d = rng.normal(size=3)
        c = u.com * rng.uniform(0, 1) ** (1 / 3) * d / np.linalg.norm(d)  # uniform in the ball
        ms.append(m)
        Is.append(0.5 * (I + I.T))
        cs.append(c)
    dt = nominal.mass.dtype
    return TargetSamples(jnp.asarray(ms, dt), jnp.asarray(np.stack(Is), dt),
                         jnp.asarray(np.stack(cs), dt))  # fmt: skip


def conservative_target(nominal: TargetParams, uncertainty: Uncertainty | float = 0.2):
    """The paper's conservative model (Sec. 4.1, Table 4): the largest mass and inertia of the
    distribution, $m_0(1 + \\epsilon_m)$ and ${}^tI_0(1 + \\epsilon_I)$, same grasp points."""
    if not isinstance(uncertainty, Uncertainty):
        uncertainty = Uncertainty.level(uncertainty)
    return TargetParams(
        nominal.mass * (1 + uncertainty.mass),
        nominal.inertia * (1 + uncertainty.inertia),
        nominal.grasp_points,
    )
