"""Checks of a simulation before it runs: time step, initial overlaps, precision.

Plain NumPy in float64 on concrete values, so a bad set-up is refused (or
warned about) before anything is compiled.

Time step. The step (``jaxdem.engine.integrate``) is kick-drift-kick with
predicted velocities; on one linear spring-dashpot contact of frequency
``omega = sqrt(k / m)`` and damping ratio ``zeta = C / (2 sqrt(k m))`` it is
a linear map whose spectral radius exceeds 1 above a critical
``omega dt`` (2 without damping, less with it; sqrt(2) for history springs).
:func:`critical_omega_dt` computes that limit from the map itself, for the two ways a spring's state
advances: from positions (the normal overlap) and as accumulated history
(the tangential, rolling and twisting springs, ``S += u dt``). Every mode of
the stiffest contacts is checked (:func:`contact_modes`); ``dt`` above the
limit of any mode is refused, and fewer than 10 steps per contact
duration (docs/parameters.md) warns.
"""

from __future__ import annotations

import functools
import math
import warnings

import numpy as np

from .._errors import InputError, JaxdemWarning, OverlapError, PrecisionWarning

__all__ = [
    "critical_omega_dt",
    "contact_modes",
    "check_time_step",
    "check_initial_overlaps",
    "check_precision",
]

MIN_STEPS_PER_CONTACT = 10  # docs/parameters.md: tau / 10 at the very least
OVERLAP_FATAL = 0.5


def _damping_factor(e):
    log_e = np.log(e)
    return -2.0 * log_e / np.sqrt(math.pi**2 + log_e**2)


def _amplification(omega_dt: np.ndarray, zeta: float, history: bool) -> np.ndarray:
    """``(K, 3, 3)`` one-step maps of ``(x, v, a)`` (units with ``omega = 1``).

    ``v_h = v + h/2 a``; the spring's state is ``x + h v_h`` (position) or
    ``x + h (v + h a)`` (history accumulated at the predicted velocity);
    ``a' = -x' - 2 zeta (v + h a)``; ``v' = v_h + h/2 a'``.
    """
    h = np.asarray(omega_dt, np.float64)
    one, zero = np.ones_like(h), np.zeros_like(h)
    x_new = np.stack([one, h, (h * h if history else 0.5 * h * h)], -1)
    v_pred = np.stack([zero, one, h], -1)
    a_new = -x_new - 2.0 * zeta * v_pred
    v_new = np.stack([zero, one, 0.5 * h], -1) + 0.5 * h[:, None] * a_new
    return np.stack([x_new, v_new, a_new], axis=1)


@functools.lru_cache(maxsize=256)
def critical_omega_dt(zeta: float, history: bool = False) -> float:
    """Largest ``omega dt`` for which the step is stable on a damped linear spring.

    ``zeta`` is the damping ratio; ``history`` selects a spring whose state is
    accumulated from velocities (tangential, rolling, twisting) instead of
    taken from positions (normal). Without damping: 2 for positions (leapfrog)
    and sqrt(2) for history springs, which take the full predicted velocity
    ``v + dt a`` over the step.
    """
    grid = np.linspace(1e-3, 4.0, 4000)

    def radius(h):
        return np.max(np.abs(np.linalg.eigvals(_amplification(h, zeta, history))), axis=-1)

    unstable = np.flatnonzero(radius(grid) > 1.0 + 1e-9)
    if unstable.size == 0:
        return float(grid[-1])
    lo, hi = (grid[unstable[0] - 1] if unstable[0] else 0.0), grid[unstable[0]]
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if radius(np.array([mid]))[0] > 1.0 + 1e-9:
            hi = mid
        else:
            lo = mid
    return float(lo)


def contact_modes(
    material, felt, contact_mass, radius, *, wall: bool, rolling: bool, twisting: bool
):
    """Frequency, damping ratio and kind of each mode of one contact type.

    Args:
        material: a :class:`jaxdem.Material` (scalar or per-wall leaves).
        felt: ``(m_normal, m_tangential, moment)`` over the particles
            (:func:`jaxdem.physics.bodies.contact_inertia`): how heavy each particle's
            body feels to a normal force, to a tangential force at its surface,
            and to a couple [kg, kg, kg m^2].
        contact_mass, radius: arrays over the particles [kg, m];
            ``contact_mass`` sets the dashpots.
        wall: a particle on a wall (reduced mass ``m``, ``R* = s``) instead of
            a pair of two such particles (``m / 2``, ``R* = s / 2``).

    Returns:
        ``[(name, omega [1/s], zeta, history, tau [s])]``, each the worst case
        over particles and materials; ``tau`` is the normal contact duration
        with the law's reduced mass (docs/parameters.md).
    """
    m_n, m_t, moment = (np.asarray(a, np.float64)[:, None] for a in felt)
    mc = np.asarray(contact_mass, np.float64)[:, None]
    s = np.asarray(radius, np.float64)[:, None]
    leaf = {k: np.atleast_1d(np.asarray(getattr(material, k), np.float64))[None, :]
            for k in ("k_n", "e_n", "k_t", "e_t", "beta")}  # fmt: skip
    red = 1.0 if wall else 0.5
    mu, mu_t, mu_c, inertia = red * m_n, red * m_t, red * mc, red * moment
    r_eff = (1.0 if wall else 0.5) * s
    fn, ft = _damping_factor(leaf["e_n"]), _damping_factor(leaf["e_t"])
    k_n, k_t, beta = leaf["k_n"], leaf["k_t"], leaf["beta"]
    c_n = fn * np.sqrt(k_n * mu_c)
    c_t = ft * np.sqrt(k_t / k_n) * np.sqrt(k_n * mu_c)
    modes = [
        ("normal", k_n, c_n, mu, False),
        ("tangential", k_t, c_t, mu_t, True),
    ]
    br = beta * r_eff
    if rolling:
        modes.append(("rolling", k_n * br**2, c_n * br**2, inertia, True))
    if twisting:
        modes.append(("twisting", 2.0 * k_t * br**2, 2.0 * c_t * br**2, inertia, True))
    out = []
    for name, k, c, inert, history in modes:
        omega = np.sqrt(k / inert)
        zeta = c / (2.0 * np.sqrt(k * inert))
        # The limit falls as damping rises: the stiffest mode at the strongest
        # damping bounds every particle and material from below.
        out.append((name, float(np.max(omega)), float(np.max(zeta)), history))
    omega_law = np.sqrt(k_n / mu_c)
    zeta_law = np.minimum(c_n / (2.0 * np.sqrt(k_n * mu_c)), 0.999999)
    tau = float(np.min(math.pi / (omega_law * np.sqrt(1.0 - zeta_law**2))))
    return [(name, omega, zeta, history, tau) for name, omega, zeta, history in out]


def check_time_step(
    dt: float, felt, contact_mass, radius, material, wall_material,
    *, rolling: bool, twisting: bool,
) -> None:  # fmt: skip
    """Refuse ``dt`` above the stability limit of any contact mode; warn below 10 steps.

    ``felt``, ``contact_mass``, ``radius``: NumPy arrays over the particles
    (:func:`contact_modes`).
    Pairs are checked when there are two or more particles, walls when
    ``wall_material`` is given (each wall with its own). ``rolling`` and
    ``twisting``: whether those springs are on.
    """
    cmass, radius = (np.asarray(a, np.float64) for a in (contact_mass, radius))
    cases = []
    if cmass.shape[0] >= 2:
        cases.append(("particle pairs", material, False))
    if wall_material is not None:
        cases.append(("particle-wall contacts", wall_material, True))
    worst = None
    tau_min = math.inf
    for label, mat, wall in cases:
        modes = contact_modes(
            mat, felt, cmass, radius, wall=wall, rolling=rolling, twisting=twisting
        )
        for name, omega, zeta, history, tau in modes:
            limit = critical_omega_dt(round(zeta, 6), history) / omega
            if worst is None or limit < worst[0]:
                worst = (limit, f"{name} springs of {label}", omega, zeta)
            tau_min = min(tau_min, tau)
    if worst is None:
        return
    limit, what, omega, zeta = worst
    if dt > limit:
        raise InputError(
            f"dt = {dt:.4g} s is above the stability limit {limit:.4g} s of the {what} "
            f"(omega = {omega:.4g} 1/s, damping ratio {zeta:.3g}): the run would gain energy "
            f"without bound. Use dt <= tau / 50 = {tau_min / 50:.4g} s "
            "(jaxdem.suggest_parameters), or softer springs."
        )
    if tau_min / dt < MIN_STEPS_PER_CONTACT:
        warnings.warn(
            f"dt = {dt:.4g} s resolves the shortest contact (tau = {tau_min:.4g} s) with only "
            f"{tau_min / dt:.3g} steps (at least {MIN_STEPS_PER_CONTACT}, 50 recommended): "
            f"restitution and friction are inaccurate. Use dt <= tau / 50 = "
            f"{tau_min / 50:.4g} s (jaxdem.suggest_parameters).",
            JaxdemWarning,
            stacklevel=3,
        )


def _minimum_image(d: np.ndarray, box) -> np.ndarray:
    if box is None:
        return d
    box = np.asarray(box, np.float64)
    return d - box * np.round(d / box)


def check_initial_overlaps(sim) -> None:
    """Refuse a start with overlaps beyond 50% of the smaller radius, naming the worst.

    Uses the neighbour lists just built (pairs of different bodies, and
    particle-wall candidates), so the cost is that of the pair list.
    """
    st, walls = sim.state, sim.params.walls
    pos = np.asarray(st.pos, np.float64)
    if st.pos_lo is not None:
        pos = pos + np.asarray(st.pos_lo, np.float64)
    radius = np.asarray(st.radius, np.float64)
    n = pos.shape[0]
    lo, hi = np.asarray(st.nbrs.lo), np.asarray(st.nbrs.hi)
    keep = hi < n
    lo, hi = lo[keep], hi[keep]
    worst, message = 0.0, None
    if lo.size:
        d = np.linalg.norm(_minimum_image(pos[hi] - pos[lo], sim.system.neighbors.periodic_box),
                           axis=1)  # fmt: skip
        ratio = (radius[lo] + radius[hi] - d) / np.minimum(radius[lo], radius[hi])
        k = int(np.argmax(ratio))
        if ratio[k] > worst:
            worst = float(ratio[k])
            i, j = int(lo[k]), int(hi[k])
            message = (
                f"particles {i} and {j} overlap by {100 * worst:.1f}% of the smaller radius "
                f"(centres {d[k]:.4g} m apart, radii {radius[i]:.4g} and {radius[j]:.4g} m)"
            )
    wp, ww = np.asarray(st.nbrs.wall_p), np.asarray(st.nbrs.wall_w)
    keep = wp < n
    wp, ww = wp[keep], ww[keep]
    if wp.size:
        point = np.asarray(walls.position(st.time), np.float64)
        normal = np.asarray(walls.normal, np.float64)
        dist = np.sum((pos[wp] - point[ww]) * normal[ww], axis=1)
        ratio = np.where(dist > -radius[wp], (radius[wp] - dist) / radius[wp], 0.0)
        k = int(np.argmax(ratio))
        if ratio[k] > worst:
            worst = float(ratio[k])
            message = (
                f"particle {int(wp[k])} overlaps wall {int(ww[k])} (normal "
                f"{np.round(normal[ww[k]], 3).tolist()}) by {100 * worst:.1f}% of its radius "
                f"(centre {dist[k]:.4g} m from the plane, radius {radius[wp[k]]:.4g} m)"
            )
    if worst > OVERLAP_FATAL:
        raise OverlapError(
            f"initial positions: {message}, beyond the 50% at which the contact law is "
            "meaningless. Move the particles apart (or shrink them) before creating the "
            "simulation; jaxdem's scenarios use random sequential addition "
            "(jaxdem.scenarios._packing) for overlap-free starts."
        )


def typical_overlap(state, params) -> float | None:
    """The smallest overlap that matters: one grain's weight, or the approach speed.

    ``m g / k_n`` for the lightest particle under uniform gravity, and
    ``v sqrt(m / k_n)`` for the largest initial speed; ``None`` when there is
    neither gravity nor motion.
    """
    m = float(np.min(np.asarray(state.mass, np.float64)))
    k_n = float(np.max(np.asarray(params.material.k_n, np.float64)))
    g = float(np.linalg.norm(np.asarray(params.gravity, np.float64)))
    v = float(np.max(np.linalg.norm(np.asarray(state.vel, np.float64), axis=-1), initial=0.0))
    candidates = [x for x in (m * g / k_n if g > 0 else None,
                              v * math.sqrt(0.5 * m / k_n) if v > 0 else None) if x]  # fmt: skip
    return min(candidates) if candidates else None


def coordinate_resolution(state) -> float:
    """Error [m] of a pair displacement due to the magnitude of the coordinates.

    Positions are carried as float pairs (``pos + pos_lo``), so the error of
    ``x_j - x_i`` from the coordinates' size is ``eps^2 max|x|``, far below
    ``eps max|x|`` of a single float.
    """
    eps = float(np.finfo(np.asarray(state.pos).dtype).eps)
    extent = float(np.max(np.abs(np.asarray(state.pos, np.float64)), initial=0.0))
    per_float = eps if state.pos_lo is None else eps * eps
    return per_float * extent


def check_precision(state, params) -> None:
    """Warn when the coordinates' size, not the radius, limits the resolved overlaps."""
    overlap = typical_overlap(state, params)
    if overlap is None:
        return
    resolution = coordinate_resolution(state)
    if resolution > 0.1 * overlap:
        extent = float(np.max(np.abs(np.asarray(state.pos, np.float64))))
        warnings.warn(
            f"coordinates up to {extent:.3g} m resolve pair displacements only to "
            f"{resolution:.2g} m in {np.asarray(state.pos).dtype}, not small against the "
            f"typical overlap {overlap:.2g} m (one grain's weight m g / k_n, or v sqrt(m / "
            "k_n)): contacts would be lost in round-off. Centre the system near the origin "
            "(or integrate in a moving frame), or use dtype=float64 "
            "(jax.config.update('jax_enable_x64', True)).",
            PrecisionWarning,
            stacklevel=4,
        )
