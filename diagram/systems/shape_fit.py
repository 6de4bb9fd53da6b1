"""Shape fits seeded by clicks (issue 12, the 2013 notes' closing paragraph): a torus of known
major and minor radius (the steering wheel's rim) or a sphere of known radius (the shifter's
handle) fitted to the organized cloud around one or more clicked points, and the grasp poses
that follow from the fit.

Pure functions of numpy arrays and an OrganizedCloud, no Drake: ``region_of_interest`` (the
cloud's points near the seeds, with normals from the organized grid), ``fit_torus``,
``fit_sphere``, ``torus_grasp`` and ``sphere_grasp``. Each fit is RANSAC for the seed pose
(hypotheses from points and their normals), then Gauss-Newton on the inliers' distances to the
surface, then checks: too few inliers, a large residual, a surface that misses a seed, no
convergence, a free-radius fit that disagrees with the known radius, or a surface crowded by
points just off it (the torus "fitted" into a flat dashboard: a real rim stands free, with
6 % as many points 6-25 mm off its surface as on it; a plane has more beside the torus than on
it) reject the fit with the reason, never silently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from diagram.types import OrganizedCloud

MAX_SCORE_POINTS = 4000       # RANSAC scores each hypothesis on at most this many points
GN_ITERATIONS = 30
GN_TOLERANCE = 1e-7           # m (or rad): a Gauss-Newton step below this has converged
SHELL_DISTANCE = 0.025        # m: points this close to a fitted surface, but not on it, are
                              # clutter (a plane through which a torus was fitted, say)


@dataclass(frozen=True)
class ShapeFit:
    """A fit's outcome, in the cloud's frame (metres). ``axis`` is the torus's unit axis,
    towards the camera (None for a sphere); ``residual`` the inliers' RMS distance to the
    surface; ``free_radius`` the major (torus) or only (sphere) radius a fit with that radius
    free found, the check against the known one."""

    shape: str
    accepted: bool
    reason: str
    center: np.ndarray | None = None
    axis: np.ndarray | None = None
    radius: float = 0.0
    tube_radius: float = 0.0
    residual: float | None = None
    inliers: int = 0
    points: int = 0
    seeds: int = 0
    seed_distances: tuple = ()
    free_radius: float | None = None
    iterations: int = 0
    hypotheses: int = 0
    clutter: float | None = None     # points 1.5·inlier_distance to SHELL_DISTANCE off the
                                     # surface, per inlier

    def to_dict(self) -> dict:
        def vec(v):
            return [float(x) for x in v] if v is not None else None

        return {"shape": self.shape, "accepted": self.accepted, "reason": self.reason,
                "center": vec(self.center), "axis": vec(self.axis), "radius": self.radius,
                "tube_radius": self.tube_radius, "residual": self.residual,
                "inliers": self.inliers, "points": self.points, "seeds": self.seeds,
                "seed_distances": [float(d) for d in self.seed_distances],
                "free_radius": self.free_radius, "iterations": self.iterations,
                "hypotheses": self.hypotheses, "clutter": self.clutter}


# ----------------------------------------------------------------------------------- points
def region_of_interest(cloud: OrganizedCloud, seeds: np.ndarray, radius: float, stride: int = 2,
                       normal_radius: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The cloud's valid points within ``radius`` (m) of every seed, every ``stride``-th pixel,
    and their unit normals towards the camera: the cross product of the organized grid's
    central differences ``normal_radius`` px either side (points whose neighbours are holes,
    or across a depth jump, are left out). Returns (points (N, 3), normals (N, 3))."""
    xyz = cloud.xyz
    h, w = xyz.shape[:2]
    k = int(normal_radius)
    seeds = np.atleast_2d(np.asarray(seeds, float))
    vv, uu = np.mgrid[k:h - k:stride, k:w - k:stride]
    p = xyz[vv, uu].astype(np.float64)
    keep = np.isfinite(p[..., 2])
    for s in seeds:
        keep &= np.sum((p - s) ** 2, axis=-1) <= radius * radius
    vv, uu, p = vv[keep], uu[keep], p[keep]
    dx = xyz[vv, uu + k].astype(np.float64) - xyz[vv, uu - k]
    dy = xyz[vv + k, uu].astype(np.float64) - xyz[vv - k, uu]
    n = np.cross(dx, dy)
    length = np.linalg.norm(n, axis=1)
    # A jump wider than 4 pixel spacings over the 2k-pixel step is an edge, not a surface.
    spacing = 2 * k * p[:, 2] / cloud.intrinsics.fx
    ok = (np.isfinite(length) & (length > 1e-12)
          & (np.linalg.norm(dx, axis=1) < 4 * spacing) & (np.linalg.norm(dy, axis=1) < 4 * spacing))
    p, n, length = p[ok], n[ok], length[ok]
    n /= length[:, None]
    flip = np.sum(n * p, axis=1) > 0
    n[flip] *= -1
    return p, n


def _perpendicular_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


# ----------------------------------------------------------------------------------- torus
def torus_distance(points: np.ndarray, center: np.ndarray, axis: np.ndarray, R: float, r: float
                   ) -> np.ndarray:
    """Signed distance (m) of each point to the torus surface (negative inside the tube)."""
    d = points - center
    h = d @ axis
    rho = np.linalg.norm(d - np.outer(h, axis), axis=1)
    return np.sqrt((rho - R) ** 2 + h ** 2) - r


def _circles(q1, q2, q3):
    """Circumcircles of the triangles (q1, q2, q3) (each (M, 3)): centres, radii, unit normals
    (NaN where the points are collinear)."""
    a, b = q2 - q1, q3 - q1
    n = np.cross(a, b)
    nn = np.sum(n * n, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = q1 + (np.sum(a * a, axis=1)[:, None] * np.cross(b, n)
                  + np.sum(b * b, axis=1)[:, None] * np.cross(n, a)) / (2 * nn[:, None])
        radius = np.linalg.norm(c - q1, axis=1)
        normal = n / np.sqrt(nn)[:, None]
    bad = nn < 1e-14
    radius[bad] = np.nan
    return c, radius, normal


def _gauss_newton(residual, x0: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, int, bool]:
    """Minimises |residual(x)|² from x0 by Gauss-Newton with forward-difference Jacobians
    (``steps`` per parameter) and step halving; returns (x, iterations, converged)."""
    x = np.asarray(x0, float).copy()
    f = residual(x)
    cost = float(f @ f)
    for it in range(1, GN_ITERATIONS + 1):
        J = np.empty((f.size, x.size))
        for j in range(x.size):
            xj = x.copy()
            xj[j] += steps[j]
            J[:, j] = (residual(xj) - f) / steps[j]
        try:
            dx = -np.linalg.lstsq(J, f, rcond=None)[0]
        except np.linalg.LinAlgError:
            return x, it, False
        scale = 1.0
        while scale > 1e-3:
            xn = x + scale * dx
            fn = residual(xn)
            cn = float(fn @ fn)
            if cn <= cost:
                break
            scale *= 0.5
        else:
            return x, it, bool(np.max(np.abs(dx)) < 1e-5)
        x, f, cost = xn, fn, cn
        if float(np.max(np.abs(scale * dx))) < GN_TOLERANCE:
            return x, it, True
    return x, GN_ITERATIONS, False


def fit_torus(points: np.ndarray, normals: np.ndarray, seeds: np.ndarray, R: float, r: float,
              *, iterations: int = 200, inlier_distance: float = 0.004,
              seed_distance: float = 0.012, min_inliers: int = 150,
              max_residual: float = 0.004, radius_tolerance: float = 0.12,
              max_clutter: float = 0.5, rng_seed: int = 0) -> ShapeFit:
    """A torus of major radius R and tube radius r through the seeds, fitted to ``points``.

    RANSAC: each hypothesis is the circle through three tube-centre points p − r·n (one point
    near the first seed, two anywhere), kept if its radius is within radius_tolerance of R;
    scored by the points within inlier_distance of its torus. Then Gauss-Newton on the
    centre and axis (R and r fixed) over the best hypothesis's inliers, re-selected at
    3 robust sigmas twice. The axis is returned pointing towards the camera (the origin)."""
    seeds = np.atleast_2d(np.asarray(seeds, float))
    n_pts = len(points)
    base = dict(shape="torus", radius=R, tube_radius=r, points=n_pts, seeds=len(seeds))
    if n_pts < min_inliers:
        return _too_few_points(n_pts, min_inliers, base)
    rng = np.random.default_rng(rng_seed)
    best, hypotheses = _torus_ransac(points, normals, seeds, R, r, rng, iterations,
                                     inlier_distance, seed_distance, radius_tolerance)
    if best is None:
        return ShapeFit(accepted=False, reason=(
            f"no torus of radius {R * 1000:.0f} mm (tube {r * 1000:.0f} mm) passes within "
            f"{2 * seed_distance * 1000:.0f} mm of the clicked point(s): of {iterations} "
            f"samples, {hypotheses} had about the right radius and none went through the "
            f"seeds"), hypotheses=hypotheses, **base)
    c, a = best
    inl = np.abs(torus_distance(points, c, a, R, r)) < inlier_distance
    its_total, converged = 0, False
    for _ in range(3):
        if inl.sum() < 6:
            break
        c, a, _, its, converged = _refine_torus(points, inl, c, a, R, r)
        its_total += its
        d = torus_distance(points, c, a, R, r)
        scale = max(1.4826 * float(np.median(np.abs(d[inl]))), 5e-4)
        inl = np.abs(d) < min(3 * scale, inlier_distance)
    d = torus_distance(points, c, a, R, r)
    count = int(inl.sum())
    residual = float(np.sqrt(np.mean(d[inl] ** 2))) if count else None
    if float(a @ (-c)) < 0:
        a = -a
    seed_d = tuple(float(x) for x in np.abs(torus_distance(seeds, c, a, R, r)))
    free = (_refine_torus(points, inl, c, a, R, r, free_radius=True)[2] if count >= 6
            else None)
    clutter = _clutter(d, count, inlier_distance)
    out = dict(center=c, axis=a, residual=residual, inliers=count, seed_distances=seed_d,
               free_radius=float(free) if free is not None else None, iterations=its_total,
               hypotheses=hypotheses, clutter=clutter, **base)
    reason = _check(count, min_inliers, residual, max_residual, seed_d, seed_distance,
                    converged, free, R, radius_tolerance, "torus", "major radius",
                    clutter, max_clutter)
    return ShapeFit(accepted=not reason, reason=reason, **out)


def _torus_ransac(points: np.ndarray, normals: np.ndarray, seeds: np.ndarray, R: float,
                  r: float, rng, iterations: int, inlier_distance: float, seed_distance: float,
                  radius_tolerance: float) -> tuple[tuple | None, int]:
    """fit_torus's RANSAC: ((centre, axis) of the hypothesis with the most points within
    ``inlier_distance``, None if none passes near the seeds), the number of hypotheses of
    about the right radius."""
    n_pts = len(points)
    tube = points - r * normals
    near = np.flatnonzero(np.linalg.norm(points - seeds[0], axis=1) < 3 * r + 0.01)
    if len(near) < 3:
        near = np.arange(n_pts)
    i1 = rng.choice(near, iterations)
    i2 = rng.integers(0, n_pts, iterations)
    i3 = rng.integers(0, n_pts, iterations)
    centers, radii, axes = _circles(tube[i1], tube[i2], tube[i3])
    ok = np.isfinite(radii) & (np.abs(radii - R) <= radius_tolerance * R)
    score_idx = (rng.choice(n_pts, MAX_SCORE_POINTS, replace=False)
                 if n_pts > MAX_SCORE_POINTS else np.arange(n_pts))
    score_pts = points[score_idx]
    best, best_count = None, -1
    for k in np.flatnonzero(ok):
        c, a = centers[k], axes[k]
        if np.max(np.abs(torus_distance(seeds, c, a, R, r))) > 2 * seed_distance:
            continue
        count = int(np.sum(np.abs(torus_distance(score_pts, c, a, R, r)) < inlier_distance))
        if count > best_count:
            best, best_count = (c, a), count
    return best, int(ok.sum())


def _refine_torus(points: np.ndarray, inl: np.ndarray, c: np.ndarray, a: np.ndarray, R: float,
                  r: float, free_radius: bool = False):
    """Gauss-Newton on the torus's centre and axis (and its major radius if ``free_radius``)
    over ``points[inl]``: (centre, unit axis, major radius, iterations, converged)."""
    a0 = a / np.linalg.norm(a)
    e1, e2 = _perpendicular_basis(a0)
    pts = points[inl]

    def unpack(x):
        axis = a0 + x[3] * e1 + x[4] * e2
        return x[:3], axis / np.linalg.norm(axis), (x[5] if free_radius else R)

    def res(x):
        cc, aa, RR = unpack(x)
        return torus_distance(pts, cc, aa, RR, r)

    x0 = np.concatenate([c, [0.0, 0.0], [R] if free_radius else []])
    steps = np.full(x0.size, 1e-6)
    x, its, conv = _gauss_newton(res, x0, steps)
    cc, aa, RR = unpack(x)
    return cc, aa, RR, its, conv


def _too_few_points(n_pts: int, min_inliers: int, base: dict) -> ShapeFit:
    return ShapeFit(accepted=False, reason=(
        f"only {n_pts} stereo points within reach of the seed (need min_inliers="
        f"{min_inliers})"), **base)


def _clutter(d: np.ndarray, count: int, inlier_distance: float) -> float:
    near = int(np.sum((np.abs(d) > 1.5 * inlier_distance) & (np.abs(d) < SHELL_DISTANCE)))
    return near / max(count, 1)


def _check(count, min_inliers, residual, max_residual, seed_d, seed_distance, converged, free,
           known, tolerance, shape, radius_name, clutter, max_clutter) -> str:
    if count < min_inliers:
        return (f"the {shape} fit has {count} inliers, fewer than min_inliers={min_inliers}")
    if residual is None or residual > max_residual:
        return (f"the {shape} fit's RMS residual {residual * 1000:.1f} mm exceeds max_residual="
                f"{max_residual * 1000:g} mm")
    worst = max(seed_d) if seed_d else 0.0
    if worst > seed_distance:
        k = int(np.argmax(seed_d)) + 1
        return (f"the fitted {shape} passes {worst * 1000:.0f} mm from clicked point {k} "
                f"(seed_distance={seed_distance * 1000:g} mm): no {shape} there")
    if not converged:
        return f"the {shape} fit did not converge in {GN_ITERATIONS} Gauss-Newton iterations"
    if free is None or abs(free - known) > tolerance * known:
        got = "none" if free is None else f"{free * 1000:.0f} mm"
        return (f"with its {radius_name} free the {shape} fit finds {got}, not the known "
                f"{known * 1000:.0f} mm (tolerance {tolerance:.0%})")
    if clutter > max_clutter:
        return (f"no {shape} there: {clutter:.2f} points per inlier lie just off the fitted "
                f"surface (6-{SHELL_DISTANCE * 1000:.0f} mm; max_clutter={max_clutter:g}): a "
                f"surface, not a free-standing {shape}")
    return ""


# ----------------------------------------------------------------------------------- sphere
def fit_sphere(points: np.ndarray, normals: np.ndarray, seed: np.ndarray, r: float, *,
               iterations: int = 200, inlier_distance: float = 0.004,
               seed_distance: float = 0.012, min_inliers: int = 150,
               max_residual: float = 0.004, radius_tolerance: float = 0.12,
               max_clutter: float = 0.5, rng_seed: int = 0) -> ShapeFit:
    """A sphere of radius r through the seed: RANSAC over the centres p − r·n of points near
    the seed, scored by the points within inlier_distance of the sphere, then Gauss-Newton on
    the centre over the inliers (re-selected at 3 robust sigmas), and a free-radius check."""
    seeds = np.atleast_2d(np.asarray(seed, float))
    n_pts = len(points)
    base = dict(shape="sphere", radius=r, points=n_pts, seeds=len(seeds))
    if n_pts < min_inliers:
        return _too_few_points(n_pts, min_inliers, base)
    rng = np.random.default_rng(rng_seed)
    candidates = points - r * normals
    near = np.flatnonzero(np.linalg.norm(points - seeds[0], axis=1) < r)
    if len(near) == 0:
        near = np.arange(n_pts)
    picks = rng.choice(near, min(iterations, len(near)), replace=False)
    best, best_count = None, -1
    for k in picks:
        c = candidates[k]
        if np.max(np.abs(np.linalg.norm(seeds - c, axis=1) - r)) > 2 * seed_distance:
            continue
        count = int(np.sum(np.abs(np.linalg.norm(points - c, axis=1) - r) < inlier_distance))
        if count > best_count:
            best, best_count = c, count
    if best is None:
        return ShapeFit(accepted=False, reason=(
            f"no sphere of radius {r * 1000:.0f} mm passes within "
            f"{2 * seed_distance * 1000:.0f} mm of the clicked point"), hypotheses=len(picks),
            **base)

    def refine(c, inl, free_radius=False):
        pts = points[inl]

        def res(x):
            return np.linalg.norm(pts - x[:3], axis=1) - (x[3] if free_radius else r)

        x0 = np.concatenate([c, [r] if free_radius else []])
        x, its, conv = _gauss_newton(res, x0, np.full(x0.size, 1e-6))
        return x[:3], (x[3] if free_radius else r), its, conv

    c = best
    inl = np.abs(np.linalg.norm(points - c, axis=1) - r) < inlier_distance
    its_total, converged = 0, False
    for _ in range(3):
        if inl.sum() < 4:
            break
        c, _, its, converged = refine(c, inl)
        its_total += its
        d = np.linalg.norm(points - c, axis=1) - r
        scale = max(1.4826 * float(np.median(np.abs(d[inl]))), 5e-4)
        inl = np.abs(d) < min(3 * scale, inlier_distance)
    d = np.linalg.norm(points - c, axis=1) - r
    count = int(inl.sum())
    residual = float(np.sqrt(np.mean(d[inl] ** 2))) if count else None
    seed_d = tuple(float(x) for x in np.abs(np.linalg.norm(seeds - c, axis=1) - r))
    free = refine(c, inl, free_radius=True)[1] if count >= 4 else None
    clutter = _clutter(d, count, inlier_distance)
    reason = _check(count, min_inliers, residual, max_residual, seed_d, seed_distance,
                    converged, free, r, radius_tolerance, "sphere", "radius", clutter,
                    max_clutter)
    return ShapeFit(accepted=not reason, reason=reason, center=c, residual=residual,
                    inliers=count, seed_distances=seed_d, clutter=clutter,
                    free_radius=float(free) if free is not None else None,
                    iterations=its_total, hypotheses=len(picks), **base)


# ----------------------------------------------------------------------------------- grasps
def torus_grasp(fit: ShapeFit, click: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rim grasp at the click's angle: (palm contact point, approach normal, palm x).

    The point is on the tube's face towards the camera (the driver's side), at the tube's
    centre line's point nearest the click; the normal is the wheel's axis towards the camera
    (the palm approaches along the axis, fingers wrapping the tube radially, one inside the
    ring and one outside: the ring's inside is free between rim and hub); palm x, along the
    finger hinges, is the rim's tangent there."""
    c, a = fit.center, fit.axis
    d = np.asarray(click, float) - c
    radial = d - (d @ a) * a
    if np.linalg.norm(radial) < 1e-9:
        radial = _perpendicular_basis(a)[0]
    radial /= np.linalg.norm(radial)
    q = c + fit.radius * radial
    tangent = np.cross(a, radial)
    return q + fit.tube_radius * a, a.copy(), tangent / np.linalg.norm(tangent)


def sphere_grasp(fit: ShapeFit, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ball grasp from ``direction`` (unit, in the fit's frame): (palm contact point on the
    sphere, approach normal = direction)."""
    n = np.asarray(direction, float)
    n = n / np.linalg.norm(n)
    return fit.center + fit.radius * n, n


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.clip(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))
    return math.degrees(math.acos(c))
