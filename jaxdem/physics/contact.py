"""The soft-sphere contact law, written for one contact (docs/model.md).

All functions broadcast over any contact axes; vectors are :class:`V3`
(three separate component arrays, see ``vec.py``). The law is evaluated from the side of
particle ``p`` with ``n_hat`` pointing from ``p`` to its neighbour ``n``
(another particle, or a wall treated as a neighbour of infinite mass and
radius). It returns the force and moment *on p*; the neighbour receives
exactly the opposite force and moment.

Sources: normal and tangential spring-dashpot with history and Coulomb limit,
Schwartz, Richardson & Michel 2012 (Granular Matter 14:363); rolling and
twisting spring-dashpot-slider, Zhang et al. 2017 (Icarus 294:98).
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from .._errors import InputError
from . import fusion as _fusion
from . import vec as V
from .material import Material, damping_factor
from .vec import V3

__all__ = ["ContactModel", "ContactHistory", "ContactGeometry", "contact_law"]


class ContactModel(eqx.Module):
    """Static choice of contact sub-models (resolved at trace time).

    Attributes:
        friction: Coulomb-limit rule. ``"cundall"`` (default) rescales the
            tangential spring so that ``|F_T| = mu_s |F_N|`` (Cundall-Strack
            truncation, continuous, smooth gradients). ``"reset"`` is
            pkdgrav's rule (Schwartz et al. 2012 with b = 0): the spring is
            set to zero and ``F_T = min(mu_s |F_N|, C_t |u_t|) t_hat``.
        rolling: include the rolling spring-dashpot-slider: ``True``,
            ``False``, or ``None`` (default: decided where the parameters are
            known, see :func:`jaxdem.engine.system.resolved`: on when any ``mu_r``
            is nonzero, and always when the parameters are traced, so
            ``jax.grad`` with respect to ``mu_r`` is right even at 0).
        twisting: the same for the twisting spring-dashpot-slider and ``mu_t``.
        clip_attractive: clip the normal force at zero when the dashpot would
            make it attractive near separation. Off by default, so a binary
            collision returns ``e_n`` (docs/model.md).
        onset: how the dashpot enters and leaves a contact between two steps.
            ``"resolved"`` (default) weights it by the fraction of the step's
            normal travel ``|u_n| dt`` spent in contact,
            ``w = clip(1/2 + x / (|u_n| dt), 0, 1)`` (a contact whose overlap
            is within half a step's travel of zero), so the impulse of the
            step that starts or ends a contact is that of the part of the step
            in contact. The forces are then continuous in time and in every
            parameter: the step-phase error of the restitution is second order
            in dt (measured at tau/50, e_n = 0.5: 0.18% worst case against
            1.9%), and pathwise derivatives through collisions equal the trend
            (d v_out / d e_n 0.99985 against a secant of 0.99974, where the
            plain law gives 0.974). ``"step"``: the plain law of Schwartz et
            al. (2012) and the peer codes, the full dashpot from the first
            overlapping step (docs/model.md, docs/gradients.md).
    """

    friction: Literal["cundall", "reset"] = eqx.field(default="cundall", static=True)
    rolling: bool | None = eqx.field(default=None, static=True)
    twisting: bool | None = eqx.field(default=None, static=True)
    clip_attractive: bool = eqx.field(default=False, static=True)
    onset: Literal["resolved", "step"] = eqx.field(default="resolved", static=True)

    def __check_init__(self):
        if self.friction not in ("cundall", "reset"):
            raise InputError(
                f"ContactModel: unknown friction rule {self.friction!r}; "
                "choose 'cundall' (Cundall-Strack rescaling) or 'reset' (pkdgrav)."
            )
        if self.onset not in ("resolved", "step"):
            raise InputError(
                f"ContactModel: unknown onset {self.onset!r}; choose 'resolved' (default) or "
                "'step' (the plain law)."
            )


class ContactHistory(NamedTuple):
    """State carried with a contact from step to step.

    slip: :class:`V3` tangential spring displacement S [m].
    roll: :class:`V3` accumulated rolling angle theta_r [rad], or ``None`` where
        the rolling term is off (a simulation holds only the springs its model
        uses: :func:`jaxdem.engine.integrate.carried`).
    twist: accumulated twisting angle phi [rad], or ``None`` where the twisting
        term is off.
    """

    slip: V3
    roll: V3 | None
    twist: Array | None

    def holding(self, rolling: bool, twisting: bool) -> ContactHistory:
        """This history with zero springs for the terms asked for that it lacks."""
        zero = lambda: jnp.zeros_like(self.slip.x)  # noqa: E731
        roll = V3(zero(), zero(), zero()) if rolling and self.roll is None else self.roll
        twist = zero() if twisting and self.twist is None else self.twist
        return ContactHistory(self.slip, roll, twist)

    @staticmethod
    def zeros(shape, dtype, *, rolling: bool = True, twisting: bool = True) -> ContactHistory:
        """Zero history of ``shape``; the rolling and twisting springs only if asked for."""
        shape = tuple(shape)
        return ContactHistory(
            V3.zeros(shape, dtype),
            V3.zeros(shape, dtype) if rolling else None,
            jnp.zeros(shape, dtype) if twisting else None,
        )


class ContactGeometry(NamedTuple):
    """Kinematics of a contact as seen from p (all broadcast together).

    n_hat: :class:`V3` unit normal from p to n.
    overlap: x = s_p + s_n - d [m]; the contact exists while x > 0.
    u: :class:`V3` velocity of n's surface relative to p's at the contact point.
    w_rel: :class:`V3` spin difference w_n - w_p [rad/s].
    w_mean: :class:`V3` mean spin of the pair, rotates the history about n_hat.
    arm_coef: (l_p - l_n) / (2 l_p l_n) [1/m], unequal-lever-arm term of the
        rolling rate (-1 / (2 l_p) for a wall).
    r_eff: R* = s_p s_n / (s_p + s_n) [m] (s_p for a wall).
    mass: reduced mass of the pair [kg] (the particle's for a wall).
    """

    n_hat: V3
    overlap: Array
    u: V3
    w_rel: V3
    w_mean: V3
    arm_coef: Array
    r_eff: Array
    mass: Array


def _carry(vec: V3, n_hat: V3, angle) -> V3:
    """Carry a tangent-plane history vector into the current contact frame.

    Projects onto the new tangent plane and rotates about n_hat by the pair's
    mean spin over the step (``angle``, to first order: it is ~dt w), then
    restores the original length, so the carry is a rotation.
    """
    projected = V.project_tangent(vec, n_hat)
    turned = projected + V.cross(n_hat, projected) * angle
    # |vec| / |turned| from norms, not sqrt(|vec|^2 / |turned|^2): the derivative of
    # the squared ratio divides by |turned|^4, which overflows float32 for slips
    # below ~1e-10 m (and gave NaN gradients through the history).
    scale = V.safe_div(V.safe_norm(vec), V.safe_norm(turned))
    return turned * scale


def _slider(state: V3, stiffness, damping: V3, cap):
    """Spring-dashpot-slider: cap ``stiffness * state + damping`` at ``cap``.

    Returns the (capped) generalised force and the spring state; where the cap
    is hit, the spring is rescaled so that spring + damper equals the cap
    (Cundall-Strack truncation); elsewhere it is returned unchanged.
    """
    trial = state * stiffness + damping
    size = V.safe_norm(trial)
    # a zero cap holds even a trial whose squared norm underflows (size 0)
    over = (size > cap) | (cap <= 0)
    value = V.where(over, trial * V.safe_div(cap, size), trial)
    state = V.where(over, (value - damping) * V.safe_div(1.0, stiffness), state)
    return value, state


def contact_law(
    model: ContactModel,
    mat: Material,
    dt,
    geom: ContactGeometry,
    hist: ContactHistory,
) -> tuple[V3, V3, V3, ContactHistory]:
    """Force, tangential force and moment on p, and the updated history.

    Returns (vectors as :class:`V3`):
        force: total contact force on p (normal + tangential) [N].
        f_t: its tangential part, whose torque on each body is taken at the
            contact point by the caller [N].
        moment: rolling + twisting moment on p [N m] (n receives ``-moment``).
        hist: updated :class:`ContactHistory` (zero where not in contact), with the
            springs ``hist`` holds and those the model uses.
    """
    hist = hist.holding(bool(model.rolling), bool(model.twisting))  # a new spring is 0
    n_hat, x = geom.n_hat, geom.overlap
    touching = x > 0
    u_dot_n = V.dot(geom.u, n_hat)
    u_t = geom.u - n_hat * u_dot_n

    # Normal spring-dashpot; C_n from e_n and the pair's reduced mass.
    sqrt_km = jnp.sqrt(mat.k_n * geom.mass)
    c_n = damping_factor(mat.e_n) * sqrt_km
    damping = c_n * u_dot_n
    if model.onset == "resolved":
        # Within half a step's normal travel of x = 0 the contact is entered or
        # left during the step: weight the dashpot by the part of the step in
        # contact, w = 1/2 + x / (|u_n| dt), so w C_n u_n = C_n (u_n / 2 +
        # sign(u_n) x / dt) (no division by the travel: finite at rest). The law
        # then acts from x = -|u_n| dt / 2.
        zone = 2.0 * jnp.abs(x) < jnp.abs(u_dot_n) * dt
        partial = c_n * (0.5 * u_dot_n + jnp.sign(u_dot_n) * x * (1.0 / dt))
        damping = jnp.where(zone, partial, jnp.where(touching, damping, 0.0))
        touching = touching | zone  # where the law acts (diagnostics count x > 0)
    f_n_mag = mat.k_n * jnp.maximum(x, 0.0) - damping  # > 0 is repulsive (along -n_hat on p)
    if model.clip_attractive:
        f_n_mag = jnp.maximum(f_n_mag, 0.0)

    # Tangential spring with history, carried with the contact.
    spin_angle = dt * V.dot(geom.w_mean, n_hat)
    slip = V.project_tangent(_carry(hist.slip, n_hat, spin_angle) + u_t * dt, n_hat)
    c_t = damping_factor(mat.e_t) * jnp.sqrt(mat.k_t / mat.k_n) * sqrt_km
    # Stage boundary: XLA would otherwise fuse (and so recompute) everything
    # above into each of the many outputs below; materialising is far cheaper.
    slip, u_t, f_n_mag, c_n, c_t, spin_angle = _fusion.stage(
        (slip, u_t, f_n_mag, c_n, c_t, spin_angle)
    )
    f_n = n_hat * (-f_n_mag)
    f_n_abs = jnp.abs(f_n_mag)
    cap = mat.mu_s * f_n_abs
    if model.friction == "cundall":
        f_t, slip = _slider(slip, mat.k_t, u_t * c_t, cap)
    else:  # pkdgrav reset rule
        trial = slip * mat.k_t + u_t * c_t
        over = (V.safe_norm(trial) > cap) | (cap <= 0)
        u_t_abs = V.safe_norm(u_t)
        sliding = u_t * V.safe_div(jnp.minimum(cap, c_t * u_t_abs), u_t_abs)
        f_t = V.where(over, sliding, trial)
        slip = V.where(over, slip * 0.0, slip)

    f_t, slip = _fusion.stage((f_t, slip))  # next stage boundary

    moment = f_t * 0.0
    roll, twist = hist.roll, hist.twist
    zero = f_t * 0.0
    br = mat.beta * geom.r_eff
    if model.rolling:
        v_r = V.project_tangent(geom.w_rel, n_hat) + V.cross(n_hat, u_t) * geom.arm_coef
        roll = V.project_tangent(_carry(roll, n_hat, spin_angle) + v_r * dt, n_hat)
        k_r = mat.k_n * br**2
        c_r = c_n * br**2
        m_r, roll = _slider(roll, k_r, v_r * c_r, mat.mu_r * br * f_n_abs)
        moment = moment + m_r
    if model.twisting:
        w_tw = V.dot(geom.w_rel, n_hat)
        twist = twist + w_tw * dt
        k_q = 2.0 * mat.k_t * br**2
        c_q = 2.0 * c_t * br**2
        trial = k_q * twist + c_q * w_tw
        cap_q = mat.mu_t * br * mat.mu_s * f_n_abs
        m_q = jnp.clip(trial, -cap_q, cap_q)
        twist = jnp.where(jnp.abs(trial) > cap_q, V.safe_div(m_q - c_q * w_tw, k_q), twist)
        moment = moment + n_hat * m_q

    if model.rolling or model.twisting:
        moment, roll, twist = _fusion.stage((moment, roll, twist))
    force = V.where(touching, f_n + f_t, zero)
    f_t = V.where(touching, f_t, zero)
    moment = V.where(touching, moment, zero)
    new_hist = ContactHistory(
        V.where(touching, slip, zero),
        None if roll is None else V.where(touching, roll, zero),
        None if twist is None else jnp.where(touching, twist, 0.0),
    )
    return force, f_t, moment, new_hist
