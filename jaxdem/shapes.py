"""Shape library for bonded aggregates ("glued spheres"), Marohnic et al. 2023, Fig. 1.

A :class:`Shape` is a rigid union of member spheres, stored in the aggregate's
body frame: offsets are relative to the centre of mass (uniform density, so
member masses are proportional to radius^3) and expressed in the principal frame
(right-handed, principal moments ascending). Inertia follows docs/model.md:
``I = sum_i m_i [(2/5 s_i^2 + |d_i|^2) 1 - d_i d_i^T]`` (overlap volume not
corrected). Orientations are unit quaternions ``(w, x, y, z)``, body -> space.
NumPy only, float64; lengths in the caller's unit (SI: m), masses in kg.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ._errors import InputError


def _inertia(d: np.ndarray, s: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Inertia tensor (3, 3) of spheres (masses m (M,), radii s (M,)) at offsets d (M, 3)."""
    diag = np.sum(m * (0.4 * s**2 + np.sum(d * d, axis=1)))
    return diag * np.eye(3) - np.einsum("i,ij,ik->jk", m, d, d)


def _principal(offsets: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Recentre offsets (M, 3) on the COM (mass ~ r^3) and rotate into the principal frame.

    Returns the new offsets (M, 3). Axes are ordered by ascending principal moment and
    form a right-handed frame. If the inertia is already diagonal the axes are only
    permuted (keeps symmetric shapes such as the cube axis-aligned despite degeneracy).
    """
    m = radii**3
    d = offsets - (m @ offsets) / m.sum()
    inertia = _inertia(d, radii, m)
    scale = max(np.trace(inertia), np.finfo(float).tiny)
    off = inertia - np.diag(np.diag(inertia))
    if np.max(np.abs(off)) <= 1e-12 * scale:
        order = np.argsort(np.diag(inertia), kind="stable")
        vecs = np.eye(3)[:, order]
    else:
        _, vecs = np.linalg.eigh(inertia)
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] = -vecs[:, 2]
    d = d @ vecs
    d[np.abs(d) < 1e-13 * max(np.max(np.abs(d)), radii.max())] = 0.0
    return d


@dataclass(frozen=True, eq=False)
class Shape:
    """A rigid aggregate of M member spheres in its principal body frame.

    Attributes:
        offsets: (M, 3) float64, member centres relative to the COM, principal frame [m].
        radii: (M,) float64, member radii [m], all > 0.
        name: label (e.g. ``"dumbbell"``).
    """

    offsets: np.ndarray
    radii: np.ndarray
    name: str = "custom"

    def __post_init__(self):
        off = np.array(self.offsets, dtype=np.float64).reshape(-1, 3)
        rad = np.array(self.radii, dtype=np.float64).reshape(-1)
        off.flags.writeable = rad.flags.writeable = False
        object.__setattr__(self, "offsets", off)
        object.__setattr__(self, "radii", rad)

    @property
    def n_spheres(self) -> int:
        """Number of member spheres M."""
        return int(self.radii.shape[0])

    @property
    def extent(self) -> float:
        """Radius of the smallest COM-centred sphere that holds every member [m]."""
        return float(np.max(np.linalg.norm(self.offsets, axis=1) + self.radii))

    def scaled(self, size: float) -> Shape:
        """Return the shape with offsets and radii multiplied by ``size`` (> 0)."""
        if not (np.isfinite(size) and size > 0):
            raise InputError(f"size must be finite and > 0, got {size!r}")
        return Shape(self.offsets * size, self.radii * size, self.name)

    def masses(self, density: float = 1.0) -> np.ndarray:
        """(M,) member masses 4/3 pi s^3 rho [kg] for density rho [kg/m^3]."""
        return 4.0 / 3.0 * np.pi * self.radii**3 * density

    def mass_properties(
        self, density: float | None = None, masses: np.ndarray | None = None
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """Total mass, inertia about the COM and principal moments.

        Give either ``density`` (kg/m^3, member masses 4/3 pi s^3 rho; default 1) or
        ``masses`` ((M,) kg or a scalar for every member). Inertia uses the docs/model.md
        convention about the mass-weighted COM of the given masses.

        Returns:
            (M_total [kg], I (3, 3) [kg m^2], principal moments (3,) ascending [kg m^2]).
        """
        if density is not None and masses is not None:
            raise InputError("give density or masses, not both")
        if masses is None:
            m = self.masses(1.0 if density is None else float(density))
        else:
            m = np.broadcast_to(np.asarray(masses, dtype=np.float64), self.radii.shape)
        total = float(m.sum())
        d = self.offsets - (m @ self.offsets) / total
        inertia = _inertia(d, self.radii, m)
        return total, inertia, np.linalg.eigvalsh(inertia)

    def place(self, position, quaternion) -> np.ndarray:
        """Space-frame member centres [m].

        Args:
            position: (..., 3) COM position(s).
            quaternion: (..., 4) unit quaternion(s) (w, x, y, z), body -> space;
                normalised if within 1e-4 of unit length, refused otherwise
                (a non-unit quaternion would stretch the shape).
        Returns:
            (..., M, 3) member centres.
        """
        pos = np.asarray(position, dtype=np.float64)
        q = unit_quaternions(quaternion)
        if pos.shape[-1:] != (3,):
            raise InputError(f"Shape.place: position must end in 3 coordinates, got {pos.shape}.")
        return rotate(q[..., None, :], self.offsets) + pos[..., None, :]


QUATERNION_TOLERANCE = 1e-4


def unit_quaternions(quaternion) -> np.ndarray:
    """``(..., 4)`` quaternions normalised, refusing any farther than 1e-4 from unit length."""
    q = np.asarray(quaternion, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise InputError(f"quaternions must end in 4 components (w, x, y, z), got {q.shape}.")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(np.abs(norm - 1.0) > QUATERNION_TOLERANCE):
        bad = np.flatnonzero(~(np.abs(norm - 1.0) <= QUATERNION_TOLERANCE))[0]
        raise InputError(
            f"quaternion {q.reshape(-1, 4)[bad].tolist()} has length "
            f"{norm.reshape(-1)[bad]:.6g}, not 1: it would stretch the shape. Normalise it "
            "(q / np.linalg.norm(q)) or use jaxdem's random_quaternions."
        )
    return q / norm


def rotate(q, v) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4) = (w, x, y, z), body -> space.

    Broadcasts; returns (..., 3). Uses v' = v + 2w (u x v) + 2 u x (u x v), u = (x, y, z).
    """
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def random_quaternions(n: int, seed: int | None = 0) -> np.ndarray:
    """(n, 4) uniformly random unit quaternions (w, x, y, z), Shoemake (1992) method."""
    u1, u2, u3 = np.random.default_rng(seed).random((3, n))
    a, b = np.sqrt(1.0 - u1), np.sqrt(u1)
    t2, t3 = 2.0 * np.pi * u2, 2.0 * np.pi * u3
    return np.stack([b * np.cos(t3), a * np.sin(t2), a * np.cos(t2), b * np.sin(t3)], axis=-1)


def custom(offsets, radii, name: str = "custom") -> Shape:
    """User-defined aggregate; overlapping members allowed.

    Args:
        offsets: (M, 3) member centres in any frame [m].
        radii: (M,) radii [m] or a scalar for all members; finite and > 0.
    Returns:
        Shape recentred on the COM (mass ~ r^3) and rotated into its principal frame.
    """
    off = np.asarray(offsets, dtype=np.float64)
    if off.ndim != 2 or off.shape[1] != 3 or off.shape[0] < 1:
        raise InputError(f"offsets must have shape (M, 3) with M >= 1, got {off.shape}")
    rad = np.asarray(radii, dtype=np.float64)
    if rad.ndim == 0:
        rad = np.full(off.shape[0], float(rad))
    if rad.shape != (off.shape[0],):
        raise InputError(f"radii must have shape ({off.shape[0]},), got {rad.shape}")
    if not (np.all(np.isfinite(off)) and np.all(np.isfinite(rad))):
        raise InputError("offsets and radii must be finite")
    if np.any(rad <= 0):
        raise InputError("radii must be > 0")
    return Shape(_principal(off, rad), rad, name)


def sphere(radius: float = 1.0) -> Shape:
    """A single free sphere of radius ``radius``."""
    return custom(np.zeros((1, 3)), radius, "sphere")


def dumbbell(radius: float = 1.0) -> Shape:
    """Two touching spheres, centres 2r apart along x."""
    return custom([[-radius, 0, 0], [radius, 0, 0]], radius, "dumbbell")


def diamond(radius: float = 1.0) -> Shape:
    """Planar diamond: a 60-degree rhombus (two equilateral triangles) of four spheres.

    Centres (+-sqrt(3) r, 0, 0) and (0, +-r, 0): all four sides and the short diagonal
    touch (2r); the long diagonal is 2 sqrt(3) r.
    """
    s3 = np.sqrt(3.0) * radius
    pts = [[-s3, 0, 0], [s3, 0, 0], [0, -radius, 0], [0, radius, 0]]
    return custom(pts, radius, "diamond")


def tetrahedron(radius: float = 1.0) -> Shape:
    """Four mutually touching spheres (regular tetrahedron of edge 2r)."""
    pts = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) * radius / np.sqrt(2.0)
    return custom(pts, radius, "tetrahedron")


def rod(radius: float = 1.0) -> Shape:
    """Four touching spheres in a line along x (centres at +-r, +-3r)."""
    return custom([[x * radius, 0, 0] for x in (-3, -1, 1, 3)], radius, "rod")


def cube(radius: float = 1.0) -> Shape:
    """Eight spheres at the corners (+-r, +-r, +-r) of a cube of side 2r."""
    g = np.array([-1.0, 1.0]) * radius
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    return custom(pts, radius, "cube")


def _pack_ellipsoid(
    n: int, radius: float, semi_axes: np.ndarray, rng: np.random.Generator, tol: float
) -> np.ndarray:
    """Pack n spheres of ``radius`` with centres inside the ellipsoid ``semi_axes - radius``.

    (1) Random sequential addition: for each sphere draw up to 500 uniform candidate
    centres in the inner ellipsoid; take the first without overlap, else the candidate
    with the smallest overlap. (2) Relaxation sweeps: a slight contraction toward the
    centre (first half of the sweeps, compacts the aggregate), then every overlapping
    pair is pushed apart symmetrically along its line of centres (Jacobi update) and
    centres leaving the inner ellipsoid are scaled radially back onto it. Sweeps stop
    once, after the compaction phase, the largest overlap is below ``tol * radius``.
    A sphere whose centre lies in the inner ellipsoid lies fully inside the hull.
    Returns centres (n, 3) in the hull frame.
    """
    inner = semi_axes - radius
    if np.any(inner <= 0):
        raise InputError("ellipsoidal hull is too small for the member radius")

    def sample(k):
        p = rng.normal(size=(k, 3))
        p *= (rng.random(k) ** (1 / 3) / np.linalg.norm(p, axis=1))[:, None]
        return p * inner

    def project(p):
        q = np.sqrt(np.sum((p / inner) ** 2, axis=-1, keepdims=True))
        return np.where(q > 1.0, p / np.maximum(q, 1e-300), p)

    pts = np.empty((n, 3))
    for i in range(n):
        cand = sample(500)
        dist = np.linalg.norm(cand[:, None, :] - pts[None, :i, :], axis=-1)
        worst = np.max(2 * radius - dist, axis=1, initial=-np.inf)
        free = np.flatnonzero(worst <= 0)
        pts[i] = cand[free[0] if free.size else np.argmin(worst)]

    n_compact, max_sweeps = 100, 5000
    eye = np.eye(n, dtype=bool)
    for sweep in range(max_sweeps):
        if sweep < n_compact:
            pts *= 0.99
        diff = pts[:, None, :] - pts[None, :, :]
        dist = np.linalg.norm(diff, axis=-1)
        ov = np.where(eye, 0.0, np.maximum(2 * radius - dist, 0.0))
        if sweep >= n_compact and ov.max() < tol * radius:
            return pts
        unit = diff / np.where(dist > 0, dist, 1.0)[..., None]
        pts = project(pts + 0.5 * np.sum((ov * 1.01)[..., None] * unit, axis=1))
    raise RuntimeError(f"irregular packing did not relax within {max_sweeps} sweeps")


def irregular(
    n: int = 155,
    seed: int = 0,
    axes: tuple[float, float, float] = (1.0, 0.8, 0.6),
    radius: float = 1.0,
    packing: float = 0.45,
    tol: float = 1e-3,
) -> Shape:
    """Irregular aggregate of n equal spheres in an ellipsoidal hull (Marohnic et al. 2023, Fig. 1).

    The hull has semi-axes ``c * axes`` with c chosen so that the member volume is
    ``packing`` times the hull volume: c = r (n / (packing prod(axes)))^(1/3).
    Spheres are placed by seeded random sequential addition and relaxed (see
    :func:`_pack_ellipsoid`); overlaps stay below ``tol * radius``. Reproducible for a
    given seed. The result is recentred and rotated into its principal frame.
    """
    ax = np.asarray(axes, dtype=np.float64)
    if n < 1 or ax.shape != (3,) or np.any(ax <= 0):
        raise InputError(f"need n >= 1 and three positive axes, got n={n}, axes={axes!r}")
    c = radius * (n / (packing * np.prod(ax))) ** (1.0 / 3.0)
    pts = _pack_ellipsoid(n, radius, c * ax, np.random.default_rng(seed), tol)
    return custom(pts, radius, "irregular")


SHAPES: dict[str, Callable[..., Shape]] = {
    "sphere": sphere,
    "dumbbell": dumbbell,
    "diamond": diamond,
    "tetrahedron": tetrahedron,
    "rod": rod,
    "cube": cube,
    "irregular": irregular,
}


def get_shape(name: str, **kw) -> Shape:
    """Build the shape called ``name`` (a key of :data:`SHAPES`) with keyword args ``kw``."""
    try:
        ctor = SHAPES[str(name).lower()]
    except KeyError:
        valid = ", ".join(sorted(SHAPES))
        raise InputError(f"unknown shape {name!r}; valid shapes: {valid}") from None
    return ctor(**kw)
