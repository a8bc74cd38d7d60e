"""Independent numpy float64 references written from docs/conventions.md (not from the diffenv code).

Used by the optics, cube-map, sampling, camera, geometry and render tests. Everything here is
plain numpy with explicit per-case branches, so a test compares two separate implementations
of the same written rules.
"""

from __future__ import annotations

import numpy as np

# -- optics (conventions.md §3) -------------------------------------------------------------


def reflect(I, N):
    I, N = np.asarray(I, float), np.asarray(N, float)
    return I - 2.0 * np.sum(N * I, axis=-1, keepdims=True) * N


def refract(I, N, eta):
    I, N = np.asarray(I, float), np.asarray(N, float)
    eta = np.asarray(eta, float)[..., None]
    d = np.sum(N * I, axis=-1, keepdims=True)
    k = 1.0 - eta**2 * (1.0 - d**2)
    t = eta * I - (eta * d + np.sqrt(np.maximum(k, 0.0))) * N
    return np.where(k < 0, 0.0, t)


def fresnel_weight(I, N, bias, scale, power):
    base = 1.0 + np.sum(np.asarray(N, float) * np.asarray(I, float), axis=-1)
    return np.clip(bias + scale * np.maximum(base, 0.0) ** power, 0.0, 1.0)


def phong(position, N, V, lights, ambient, diffuse, specular, shininess):
    """``lights``: list of (kind, vector, color) with kind "point" or "directional"."""
    position, N, V = (np.asarray(x, float) for x in (position, N, V))
    col = np.broadcast_to(np.asarray(ambient, float), position.shape).copy()
    for kind, vec, color in lights:
        L = np.asarray(vec, float) - position if kind == "point" else np.broadcast_to(np.asarray(vec, float), position.shape)
        L = L / np.linalg.norm(L, axis=-1, keepdims=True)
        ndl = np.sum(N * L, axis=-1)
        R = 2.0 * ndl[..., None] * N - L  # reflect(-L, N)
        rdv = np.maximum(np.sum(R * V, axis=-1), 0.0)
        spec = np.where(ndl > 0, rdv**shininess, 0.0)
        col = col + np.asarray(color, float) * (
            np.asarray(diffuse, float) * np.maximum(ndl, 0.0)[..., None] + np.asarray(specular, float) * spec[..., None]
        )
    return col


# -- cube-map face table (conventions.md §2) ---------------------------------------------------


def face_st(d):
    """Scalar face selection for one direction, branch by branch from the conventions.md table."""
    rx, ry, rz = (float(x) for x in d)
    ax, ay, az = abs(rx), abs(ry), abs(rz)
    if ax >= ay and ax >= az:
        face, sc, tc, ma = (0, -rz, -ry, rx) if rx >= 0 else (1, rz, -ry, rx)
    elif ay >= az:
        face, sc, tc, ma = (2, rx, rz, ry) if ry >= 0 else (3, rx, -rz, ry)
    else:
        face, sc, tc, ma = (4, rx, -ry, rz) if rz >= 0 else (5, -rx, -ry, rz)
    if ma == 0:
        return 0, 0.5, 0.5
    return face, (sc / abs(ma) + 1) / 2, (tc / abs(ma) + 1) / 2


def face_point(face, s, t):
    """Point on the unit cube of face ``face`` at (s, t) (s, t may lie outside [0, 1])."""
    sc, tc = 2 * s - 1, 2 * t - 1
    # Solve the conventions.md face table for (rx, ry, rz) with |ma| = 1.
    return {
        0: (1.0, -tc, -sc),
        1: (-1.0, -tc, sc),
        2: (sc, 1.0, tc),
        3: (sc, -1.0, -tc),
        4: (sc, -tc, 1.0),
        5: (-sc, -tc, -1.0),
    }[int(face)]


def _texel(faces, f, r, c, edges):
    S = faces.shape[1]
    rin, cin = 0 <= r < S, 0 <= c < S
    if rin and cin:
        return faces[f, r, c]
    if edges == "clamp":
        return faces[f, min(max(r, 0), S - 1), min(max(c, 0), S - 1)]
    if rin != cin:
        # One texel past an edge: the neighbouring face's texel whose area holds the point.
        g, s, t = face_st(face_point(f, (c + 0.5) / S, (r + 0.5) / S))
        return faces[g, min(int(np.floor(t * S)), S - 1), min(int(np.floor(s * S)), S - 1)]
    # Corner: the average of the three texels that exist.
    rc, cc = min(max(r, 0), S - 1), min(max(c, 0), S - 1)
    return (faces[f, rc, cc] + _texel(faces, f, rc, c, edges) + _texel(faces, f, r, cc, edges)) / 3.0


def sample_one(faces, d, filter="bilinear", edges="clamp"):
    """One cube-map lookup: texel centres at u = s*S - 0.5, weights from floor(u)."""
    faces = np.asarray(faces, float)
    if not np.any(np.asarray(d) != 0):
        return np.zeros(faces.shape[-1])
    S = faces.shape[1]
    f, s, t = face_st(d)
    if filter == "nearest":
        return faces[f, min(int(np.floor(t * S)), S - 1), min(int(np.floor(s * S)), S - 1)]
    u, v = s * S - 0.5, t * S - 0.5
    c0, r0 = int(np.floor(u)), int(np.floor(v))
    a, b = u - c0, v - r0
    tx = lambda r, c: _texel(faces, f, r, c, edges)  # noqa: E731
    top = (1 - a) * tx(r0, c0) + a * tx(r0, c0 + 1)
    bot = (1 - a) * tx(r0 + 1, c0) + a * tx(r0 + 1, c0 + 1)
    return (1 - b) * top + b * bot


def sample(faces, dirs, filter="bilinear", edges="clamp"):
    dirs = np.asarray(dirs, float)
    flat = dirs.reshape(-1, 3)
    out = np.stack([sample_one(faces, d, filter, edges) for d in flat])
    return out.reshape(dirs.shape[:-1] + (out.shape[-1],))


def texel_directions(S):
    """Unit directions of every texel centre, ``(6, S, S, 3)``."""
    out = np.zeros((6, S, S, 3))
    for f in range(6):
        for r in range(S):
            for c in range(S):
                p = np.array(face_point(f, (c + 0.5) / S, (r + 0.5) / S))
                out[f, r, c] = p / np.linalg.norm(p)
    return out


def smooth_colour(d):
    """A smooth RGB function of direction (for continuity tests)."""
    d = np.asarray(d, float)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([0.5 + 0.4 * x * y + 0.1 * z, 0.5 + 0.3 * np.sin(2 * x + z), 0.4 + 0.2 * y + 0.2 * x * z], axis=-1)


# -- camera and geometry ---------------------------------------------------------------------


def camera_ray(eye, target, up, fov_y, width, height, row, col, ox=0.5, oy=0.5):
    """gluLookAt pinhole: the unit direction through image point (col + ox, row + oy)."""
    eye, target, up = (np.asarray(x, float) for x in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    th = np.tan(np.radians(fov_y) / 2)
    x = (2 * (col + ox) / width - 1) * th * width / height
    y = (1 - 2 * (row + oy) / height) * th
    d = x * s + y * u + f
    return d / np.linalg.norm(d)


def sphere_hit(o, d, center, radius):
    """Smallest t > 0 of |o + t d - c| = r (closed-form quadratic), or None."""
    oc = np.asarray(o, float) - np.asarray(center, float)
    d = np.asarray(d, float)
    a = d @ d
    b = 2 * oc @ d
    c = oc @ oc - radius**2
    disc = b * b - 4 * a * c
    if disc < 0:
        return None
    roots = sorted([(-b - np.sqrt(disc)) / (2 * a), (-b + np.sqrt(disc)) / (2 * a)])
    pos = [r for r in roots if r > 0]
    return pos[0] if pos else None


def torus_roots(o, d, center, axis, major, minor):
    """Real roots of the torus quartic along o + t d (numpy.roots), sorted, with their |imag| margin.

    ``(|p|^2 + R^2 - r^2)^2 - 4 R^2 (|p|^2 - (p.a)^2) = 0`` with ``p = o + t d - c``.
    Returns (real roots, smallest |imag| among the complex ones) for conditioning checks.
    """
    P = np.polynomial.polynomial
    o = np.asarray(o, float) - np.asarray(center, float)
    d = np.asarray(d, float)
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    pp = np.array([o @ o, 2 * o @ d, d @ d])  # |p|^2 as a polynomial in t (low order first)
    pa = np.array([o @ a, d @ a])
    g = pp.copy()
    g[0] += major**2 - minor**2
    quartic = P.polysub(P.polymul(g, g), 4 * major**2 * P.polysub(pp, P.polymul(pa, pa)))
    r = np.roots(quartic[::-1])
    real = np.sort(r[np.abs(r.imag) < 1e-7].real)
    cplx = r[np.abs(r.imag) >= 1e-7]
    return real, (np.min(np.abs(cplx.imag)) if cplx.size else np.inf), quartic


def torus_normal(p, center, axis, major):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    rel = np.asarray(p, float) - np.asarray(center, float)
    radial = rel - (rel @ a) * a
    radial /= np.linalg.norm(radial)
    n = rel - major * radial
    return n / np.linalg.norm(n)
