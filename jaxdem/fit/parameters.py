"""Suggest and check contact parameters (k_n, k_t, C_n, dt), after pkdgrav's ``demparams``.

The rules are those of docs/parameters.md (Schwartz, Richardson & Michel 2012,
Granular Matter 14:363, Sects. 2.1 and 2.7):

- kinetic regime: ``k_n = m (v_max / x_max)^2`` with ``x_max = overlap * s``;
- static regime, confining pressure ``P``: a grain carries ``F ~ P pi s^2 / phi``
  (the load of the column area one grain occupies in a layer of areal packing
  ``phi``), so ``k_n = F / x_max``;
- static regime, pile of height ``H`` under gravity ``g``:
  ``k_n = phi rho g H s^2 / x_max`` (pkdgrav's ``demparams``; ``~65 rho g H s``
  for ``phi = 0.65`` and ``x_max = 0.01 s``);
- contact duration ``tau = pi / sqrt(k_n/mu - (C_n/(2 mu))^2)`` and
  ``dt = tau / 50`` (``tau / 10`` at the very least), with the heaviest body
  and the smallest radius of the system.

Everything here is plain numpy (float64); only :meth:`ParameterSuggestion.material`
builds a (JAX) :class:`jaxdem.Material`.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from .._errors import InputError, JaxdemWarning, OverlapWarning
from ..physics.material import Material

__all__ = ["ParameterSuggestion", "ParameterCheck", "suggest_parameters", "check_parameters"]

_MIN_STEPS = 10  # docs/parameters.md: tau / 10 at the very least
_WARN_OVERLAP = 0.03  # docs/parameters.md: warn above 3% of the smaller radius
_RULES = {
    "kinetic": "k_n = m (v_max / x_max)^2",
    "pressure": "k_n = P pi s^2 / (phi x_max)",
    "gravity": "k_n = phi rho g H s^2 / x_max",
}


def _damping_factor(e):
    """``-2 ln(e) / sqrt(pi^2 + ln(e)^2)``, so that ``C = factor * sqrt(k mu)``."""
    log_e = np.log(e)
    return -2.0 * log_e / np.sqrt(math.pi**2 + log_e**2)


def _damping(k, e, mu):
    """Dashpot ``C`` [kg/s] giving restitution ``e`` for spring ``k`` and reduced mass ``mu``."""
    return _damping_factor(e) * np.sqrt(k * mu)


def _duration(k, c, mu):
    """Contact duration ``pi / sqrt(k/mu - (C/(2 mu))^2)`` [s] of a damped linear spring."""
    return math.pi / np.sqrt(k / mu - (c / (2.0 * mu)) ** 2)


def _positive(name, value):
    """Return ``value`` as a float64 array, or raise if any entry is not finite and > 0."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0 or not np.all(np.isfinite(arr)) or not np.all(arr > 0):
        raise InputError(f"{name} must be finite and > 0 (got {value!r}).")
    return arr


def _restitution(name, value):
    e = float(value)
    if not 0.0 < e <= 1.0:
        raise InputError(f"{name} must lie in (0, 1]; use {name}=1 for no damping (got {value!r}).")
    return e


@dataclasses.dataclass(frozen=True)
class ParameterSuggestion:
    """Contact parameters proposed by :func:`suggest_parameters` (SI units).

    Attributes:
        k_n: normal spring constant [N/m].
        k_t: tangential spring constant, ``2/7 k_n`` [N/m].
        c_n: normal dashpot for a pair of two heaviest bodies (``mu = m/2``) [kg/s].
        c_n_wall: normal dashpot for the heaviest body on a wall (``mu = m``) [kg/s].
        tau: pair contact duration (``mu = m/2``) [s]; the shorter of the two.
        tau_wall: wall contact duration (``mu = m``) [s].
        dt: time step ``tau / steps_per_contact`` [s].
        steps_per_contact: steps per pair contact.
        regime: which rule governed ``k_n``: ``"kinetic"``, ``"pressure"`` or ``"gravity"``.
        max_overlap_fraction: design overlap ``x_max / s`` the spring was sized for.
        radius: smallest radius used [m].
        mass: heaviest body's mass used [kg].
        e_n, e_t: normal and tangential restitution.
        candidates: ``(regime, k_n)`` for every regime that was given.
        notes: extra remarks printed under the table.
    """

    k_n: np.float64
    k_t: np.float64
    c_n: np.float64
    c_n_wall: np.float64
    tau: np.float64
    tau_wall: np.float64
    dt: np.float64
    steps_per_contact: int
    regime: str
    max_overlap_fraction: np.float64
    radius: np.float64
    mass: np.float64
    e_n: float
    e_t: float
    candidates: tuple[tuple[str, np.float64], ...] = ()
    notes: tuple[str, ...] = ()

    def material(self, mu_s=0.5, mu_r=0.0, mu_t=0.0, beta=0.5) -> Material:
        """A :class:`jaxdem.Material` with these ``k_n``, ``k_t``, ``e_n``, ``e_t``.

        The dashpots are not stored: the contact law derives ``C_n`` from ``e_n``
        and each pair's reduced mass, so ``c_n``/``c_n_wall`` here are for reference.
        """
        return Material(
            self.k_n,
            self.e_n,
            k_t=self.k_t,
            e_t=self.e_t,
            mu_s=mu_s,
            mu_r=mu_r,
            mu_t=mu_t,
            beta=beta,
        )

    def __str__(self) -> str:
        pct = 100.0 * self.max_overlap_fraction
        x_max = self.max_overlap_fraction * self.radius
        rows = [
            ("radius", self.radius, "m", "smallest radius s (sets x_max)"),
            ("mass", self.mass, "kg", "heaviest body m (sets tau and the dashpots)"),
            ("x_max", x_max, "m", f"design max overlap, {pct:.3g}% of s"),
            ("k_n", self.k_n, "N/m", f"normal spring, {self.regime}: {_RULES[self.regime]}"),
            ("k_t", self.k_t, "N/m", "tangential spring, 2/7 k_n"),
            ("e_n", self.e_n, "-", "normal restitution"),
            ("e_t", self.e_t, "-", "tangential restitution (1: no tangential damping)"),
            ("c_n", self.c_n, "kg/s", "normal dashpot, pair of heaviest bodies (mu = m/2)"),
            ("c_n_wall", self.c_n_wall, "kg/s", "normal dashpot, body on a wall (mu = m)"),
            ("tau", self.tau, "s", "pair contact duration (mu = m/2)"),
            ("tau_wall", self.tau_wall, "s", "wall contact duration (mu = m)"),
            ("dt", self.dt, "s", f"time step, tau / {self.steps_per_contact}"),
        ]
        lines = [
            f"jaxdem parameter suggestion ({self.regime} regime governs k_n)",
            f"  {'quantity':<9} {'value':>11} {'unit':<5} meaning",
        ]
        for name, value, unit, why in rows:
            text = f"{value:.4g}" if unit == "-" else f"{value:.4e}"
            lines.append(f"  {name:<9} {text:>11} {unit:<5} {why}")
        if len(self.candidates) > 1:
            lines.append("  k_n by regime (the stiffest governs):")
            for name, k in self.candidates:
                mark = "  <- governs" if name == self.regime else ""
                lines.append(f"    {name:<9} {k:.4e} N/m{mark}")
        lines += [f"  note: {note}" for note in self.notes]
        return "\n".join(lines)


def suggest_parameters(
    radius,
    *,
    mass=None,
    density=None,
    v_max=None,
    pressure=None,
    gravity=None,
    height=None,
    packing=0.6,
    overlap=0.01,
    e_n=0.5,
    e_t=1.0,
    steps_per_contact=50,
) -> ParameterSuggestion:
    """Propose ``k_n``, ``k_t``, dashpots and ``dt`` for a soft-sphere run.

    Args:
        radius: sphere radii [m], scalar or array; the smallest is used.
        mass: body masses [kg], scalar or array; the largest is used. For
            aggregates pass the body (not member-sphere) masses.
        density: material density [kg/m^3], scalar or array broadcastable with
            ``radius``. Without ``mass``, the heaviest sphere
            ``max(4/3 pi r^3 rho)`` is used. The gravity regime needs a density;
            without one it takes ``mass / (4/3 pi s^3)`` (conservative).
        v_max: expected largest impact speed [m/s] (kinetic regime).
        pressure: confining pressure [Pa] (static regime).
        gravity, height: gravitational acceleration [m/s^2] and pile height [m]
            (static regime); give both or neither.
        packing: packing fraction phi of the granular bed, in (0, 1].
        overlap: design maximum overlap as a fraction of the smallest radius, in (0, 0.5).
        e_n, e_t: normal and tangential restitution, in (0, 1].
        steps_per_contact: time steps per pair contact (50 recommended, warns below 10).

    Returns:
        A :class:`ParameterSuggestion`; ``print`` it for a table.

    Raises:
        ValueError: nonpositive or non-finite inputs, no regime, ``overlap`` not
            in (0, 0.5), restitution outside (0, 1], neither mass nor density.
    """
    s = np.min(_positive("radius", radius))
    if not 0.0 < float(overlap) < 0.5:
        raise InputError(
            f"overlap is a fraction of the radius and must lie in (0, 0.5), e.g. 0.01 "
            f"(got {overlap!r}); overlaps of 50% are fatal (docs/parameters.md)."
        )
    overlap = np.float64(overlap)
    if not 0.0 < float(packing) <= 1.0:
        raise InputError(f"packing must lie in (0, 1], e.g. 0.6 (got {packing!r}).")
    packing = np.float64(packing)
    e_n = _restitution("e_n", e_n)
    e_t = _restitution("e_t", e_t)
    if isinstance(steps_per_contact, bool) or int(steps_per_contact) != steps_per_contact:
        raise InputError(f"steps_per_contact must be an integer (got {steps_per_contact!r}).")
    steps_per_contact = int(steps_per_contact)
    if steps_per_contact < 1:
        raise InputError(f"steps_per_contact must be >= 1 (got {steps_per_contact}).")

    rho = None if density is None else _positive("density", density)
    if mass is not None:
        m = np.max(_positive("mass", mass))
    elif rho is not None:
        r_all = np.asarray(radius, dtype=np.float64)
        m = np.max(4.0 / 3.0 * math.pi * r_all**3 * rho)
    else:
        raise InputError("Give mass= (heaviest body, kg) or density= (kg/m^3).")

    if (gravity is None) != (height is None):
        raise InputError("The gravity regime needs both gravity= (m/s^2) and height= (m).")

    x_max = overlap * s
    notes = []
    candidates = []
    if v_max is not None:
        v = np.max(_positive("v_max", v_max))
        candidates.append(("kinetic", m * (v / x_max) ** 2))
    if pressure is not None:
        p = np.max(_positive("pressure", pressure))
        candidates.append(("pressure", p * math.pi * s**2 / (packing * x_max)))
    if gravity is not None:
        g = np.max(_positive("gravity", gravity))
        h = np.max(_positive("height", height))
        if rho is None:
            rho_g = m / (4.0 / 3.0 * math.pi * s**3)
            notes.append(f"gravity regime: density taken as mass/(4/3 pi s^3) = {rho_g:.4g} kg/m^3")
        else:
            rho_g = np.max(rho)
        candidates.append(("gravity", packing * rho_g * g * h * s**2 / x_max))
        notes.append(
            f"gravity rule is pkdgrav's; pressure=phi rho g H would give {math.pi / packing:.3g}x "
            "its k_n (docs/parameters.md)"
        )
        v_ff = math.sqrt(2.0 * g * h)
        notes.append(f"free-fall speed from the pile top sqrt(2 g H) = {v_ff:.4g} m/s")
        if v_max is None or np.max(v_max) < v_ff:
            notes.append("grains falling from the pile top reach it; consider v_max >= that speed")
    if not candidates:
        raise InputError(
            "No regime given: pass v_max= (kinetic), pressure= (static) or gravity= and height= "
            "(static pile)."
        )

    regime, k_n = max(candidates, key=lambda item: item[1])  # first of equals wins
    if overlap > _WARN_OVERLAP:
        warnings.warn(
            f"overlap={float(overlap):g} exceeds the 3% that jaxdem warns about at run time; "
            "use 0.01 unless you accept large overlaps.",
            OverlapWarning,
            stacklevel=2,
        )
    if steps_per_contact < _MIN_STEPS:
        warnings.warn(
            f"steps_per_contact={steps_per_contact} is below {_MIN_STEPS}: contacts are "
            "under-resolved and energy is not conserved; use 50 (or at least 10).",
            JaxdemWarning,
            stacklevel=2,
        )

    mu_pair, mu_wall = m / 2.0, m
    c_n = _damping(k_n, e_n, mu_pair)
    c_n_wall = _damping(k_n, e_n, mu_wall)
    tau = _duration(k_n, c_n, mu_pair)
    return ParameterSuggestion(
        k_n=np.float64(k_n),
        k_t=np.float64(2.0 / 7.0 * k_n),
        c_n=np.float64(c_n),
        c_n_wall=np.float64(c_n_wall),
        tau=np.float64(tau),
        tau_wall=np.float64(_duration(k_n, c_n_wall, mu_wall)),
        dt=np.float64(tau / steps_per_contact),
        steps_per_contact=steps_per_contact,
        regime=regime,
        max_overlap_fraction=overlap,
        radius=np.float64(s),
        mass=np.float64(m),
        e_n=e_n,
        e_t=e_t,
        candidates=tuple((name, np.float64(k)) for name, k in candidates),
        notes=tuple(notes),
    )


@dataclasses.dataclass(frozen=True)
class ParameterCheck:
    """What :func:`check_parameters` found (SI units).

    Attributes:
        tau: pair contact duration (``mu = m/2``) [s].
        tau_wall: wall contact duration (``mu = m``) [s].
        dt: the time step checked [s].
        steps_per_contact: ``tau / dt`` (pair contacts, the shortest).
        overlap_fraction: undamped pair overlap ``v_max sqrt(mu/k_n) / s``
            at ``mu = m/2``, or ``None`` without ``v_max``.
        overlap_fraction_wall: the same on a wall (``mu = m``), the larger one.
    """

    tau: np.float64
    tau_wall: np.float64
    dt: np.float64
    steps_per_contact: np.float64
    overlap_fraction: np.float64 | None = None
    overlap_fraction_wall: np.float64 | None = None

    def __str__(self) -> str:
        lines = [
            f"  tau       {self.tau:>11.4e} s     pair contact duration (mu = m/2)",
            f"  tau_wall  {self.tau_wall:>11.4e} s     wall contact duration (mu = m)",
            f"  dt        {self.dt:>11.4e} s     time step checked",
            f"  steps     {self.steps_per_contact:>11.1f} -     steps per pair contact, tau/dt"
            " (50 recommended, >= 10)",
        ]
        if self.overlap_fraction is not None:
            lines += [
                f"  overlap   {100 * self.overlap_fraction:>10.3f}% -     max pair overlap / s at"
                " v_max (undamped)",
                f"  ov. wall  {100 * self.overlap_fraction_wall:>10.3f}% -     max wall overlap / s"
                " at v_max (undamped; warn > 3%)",
            ]
        return "jaxdem parameter check\n" + "\n".join(lines)


def check_parameters(material, radius, mass, dt, v_max=None) -> ParameterCheck:
    """Check a :class:`jaxdem.Material` and time step against the rules of docs/parameters.md.

    Args:
        material: the contact parameters; array-valued ``k_n``/``e_n`` (walls) are
            checked entry by entry and the worst case is reported.
        radius: radii [m] (smallest used); mass: body masses [kg] (largest used).
        dt: time step [s].
        v_max: largest impact speed [m/s]; enables the overlap estimate
            ``x_max = v_max sqrt(mu / k_n)`` (undamped spring: an upper bound).

    Returns:
        A :class:`ParameterCheck`; ``print`` it for a table.

    Warns:
        JaxdemWarning: fewer than 10 steps per pair contact.
        OverlapWarning: expected overlap above 3% of the smallest radius.
    """
    s = np.min(_positive("radius", radius))
    m = np.max(_positive("mass", mass))
    dt_arr = _positive("dt", dt)
    if dt_arr.ndim:
        raise InputError(f"dt must be a scalar (got shape {dt_arr.shape}).")
    dt = np.float64(dt_arr)
    k_n = _positive("material.k_n", np.asarray(material.k_n))
    e_n = np.asarray(material.e_n, dtype=np.float64)
    mu_pair, mu_wall = m / 2.0, m
    tau = np.min(_duration(k_n, _damping(k_n, e_n, mu_pair), mu_pair))
    tau_wall = np.min(_duration(k_n, _damping(k_n, e_n, mu_wall), mu_wall))
    steps = tau / dt
    ov = ov_wall = None
    if v_max is not None:
        v = np.max(_positive("v_max", v_max))
        ov = np.float64(np.max(v * np.sqrt(mu_pair / k_n)) / s)
        ov_wall = np.float64(np.max(v * np.sqrt(mu_wall / k_n)) / s)
    report = ParameterCheck(
        tau=np.float64(tau),
        tau_wall=np.float64(tau_wall),
        dt=dt,
        steps_per_contact=np.float64(steps),
        overlap_fraction=ov,
        overlap_fraction_wall=ov_wall,
    )
    if steps < _MIN_STEPS:
        warnings.warn(
            f"dt={float(dt):.3g} s gives {float(steps):.3g} steps per contact "
            f"(tau={float(tau):.3g} s), below {_MIN_STEPS}: "
            f"reduce dt to ~tau/50 = {float(tau) / 50:.3g} s.",
            JaxdemWarning,
            stacklevel=2,
        )
    if ov_wall is not None and ov_wall > _WARN_OVERLAP:
        warnings.warn(
            f"expected overlap at v_max={float(v):g} m/s is {100 * float(ov_wall):.3g}% of the "
            f"smallest radius (> 3%): stiffen k_n (suggest_parameters(v_max=...)).",
            OverlapWarning,
            stacklevel=2,
        )
    return report
