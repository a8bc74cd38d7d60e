"""Fit results: values, standard errors, correlations, identifiability, and their JSON form."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

import diffenv
from diffenv import exported

from .nuisance import is_nuisance
from .params import ParamSpace
from .problem import Problem

__all__ = ["NULL_TOL", "FitResult", "uncertainty"]

# Columns of the scaled Jacobian closer to dependent than sqrt(float64 eps) are not separable
# (the rank rule of the report, and of fitting.normal.gauss_newton_within).
NULL_TOL = 1e-7


def _fmt(x) -> str:
    """A value for the summary and the repr: ``.6g`` for a scalar, ``[a, b, ...]`` for an array."""
    a = np.asarray(x, dtype=float)
    return f"{float(a):.6g}" if a.ndim == 0 else "[" + ", ".join(f"{float(e):.6g}" for e in a.ravel()) + "]"


@dataclasses.dataclass
class FitResult:
    """The outcome of :func:`fitting.fit`.

    Attributes:
        model: the shading model fitted.
        params: the fitted material pytree (same structure the renderer takes).
        stderr: per material parameter name, the standard error in the parameter's units
            (``0`` for fixed parameters).
        correlation: ``(p, p)`` correlation matrix of the free natural parameters (``labels``).
        labels: names of the free natural-parameter entries (``eta[0]``, ``bias``, ...).
        cost: final ``0.5 * sum(residual^2)``; rmse: root mean square residual per entry.
        steps: solver steps of the final local solve (plus earlier stages in ``stage_steps``).
        seconds: wall time of the whole fit.
        result: optimistix result message (``"successful"`` or the failure).
        solution: the optimistix ``Solution`` of the final local solve (``None`` if interrupted early).
        flags: per label, why the data does not determine it (absent when it is determined).
        condition_number: of the column-scaled Jacobian; rank: its numerical rank.
        history: cost after each residual evaluation of every local solve, in order.
        strategy: a log of what the global strategy did.
        interrupted: true when the fit was stopped (Ctrl-C / SIGTERM) and holds the best so far.
        fixed: the parameters held fixed.
        selection: for ``model="auto"``, each candidate's cost, BIC and the reason for the choice.
        num_residuals: the weighted residual entries (masked pixels x 3).
        noise: the images' noise standard deviation the verdict used (``None``: no estimate);
            noise_source: ``"given"`` (``fit(noise=...)``) or ``"estimated"`` (from the targets).
        residual_ratio: ``rmse`` over the noise (floored at 8-bit quantisation); above 3 the
            flag ``flags["model"]`` says the model does not explain the images (:mod:`fitting.verdict`).
        nuisance: the nuisance parameters fitted or fixed (:mod:`fitting.nuisance`): per name
            ``{"value": ..., "stderr": ..., "fixed": bool}`` (empty when the fit had none).
    """

    model: str
    params: object
    stderr: dict
    correlation: Float[np.ndarray, "p p"]
    labels: list
    cost: float
    rmse: float
    steps: int
    seconds: float
    result: str
    solution: object
    flags: dict
    condition_number: float
    rank: int
    history: list
    strategy: list
    interrupted: bool = False
    fixed: dict = dataclasses.field(default_factory=dict)
    selection: dict | None = None
    num_residuals: int = 0
    noise: float | None = None
    noise_source: str | None = None
    residual_ratio: float | None = None
    nuisance: dict = dataclasses.field(default_factory=dict)

    def __repr__(self) -> str:
        # The dataclass repr would print the whole optimistix solution (its solver state).
        params = "{" + ", ".join(f"{k}: {_fmt(v)}" for k, v in self.params_dict.items()) + "}"
        return (
            f"FitResult(model={self.model!r}, params={params}, rmse={self.rmse:.4g}, steps={self.steps}, "
            f"interrupted={self.interrupted}, flags={len(self.flags)})"
        )

    @property
    def params_dict(self) -> dict:
        """The fitted parameters by material name (:func:`diffenv.materials.params_to_dict`)."""
        return diffenv.materials.params_to_dict(self.params)

    def to_json(self) -> dict:
        """The ``result.json`` form: plain numbers and lists."""

        def clean(x):
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, (list, tuple)):
                return [clean(v) for v in x]
            if isinstance(x, (np.ndarray, jnp.ndarray)):
                return clean(np.asarray(x).tolist())
            if isinstance(x, float) and not math.isfinite(x):
                return None
            return x

        return clean(
            {
                "model": self.model,
                "params": self.params_dict,
                "stderr": self.stderr,
                "flags": self.flags,
                "fixed": self.fixed,
                "rmse": float(self.rmse),
                "cost": float(self.cost),
                "steps": int(self.steps),
                "seconds": float(self.seconds),
                "result": self.result,
                "interrupted": self.interrupted,
                "condition_number": float(self.condition_number),
                "rank": int(self.rank),
                "labels": self.labels,
                "correlation": np.asarray(self.correlation),
                "strategy": self.strategy,
                "selection": self.selection,
                "noise": None if self.noise is None else float(self.noise),
                "noise_source": self.noise_source,
                "residual_ratio": None if self.residual_ratio is None else float(self.residual_ratio),
                "nuisance": self.nuisance,
            }
        )

    def summary(self) -> str:
        """A short human-readable table of values and standard errors."""
        lines = [f"model {self.model}: rmse {self.rmse:.3g}, {self.steps} steps, {self.seconds:.2f} s, {self.result}"]
        for k, v in self.params_dict.items():
            se = self.stderr.get(k)
            lines.append(f"  {k:10s} {_fmt(v)}  +- {_fmt(se) if se is not None else '-'}")
        for k, d in self.nuisance.items():
            lines.append(f"  {k:10s} {_fmt(d['value'])}  +- {_fmt(d['stderr'])}{'  (fixed)' if d['fixed'] else ''}")
        if self.residual_ratio is not None:
            lines.append(f"  noise {self.noise:.3g} ({self.noise_source}); residual rmse / noise {self.residual_ratio:.2f}")
        for k, why in self.flags.items():
            lines.append(f"  flag {k}: {why}")
        return "\n".join(lines)


@exported.filter_jit
def _residual_and_jacobian(problem, space, flat, fixed):
    def resid(f):
        th = space.flat_to_theta(f)
        return jnp.concatenate([jnp.ravel(r) for r in jax.tree.leaves(problem.residuals(*space.split(th, fixed)))])

    return resid(flat), jax.jacfwd(resid)(flat)


@exported.filter_jit
def _material_jacobian(space, flat, fixed):
    """The material's free entries at ``flat``: their names and shapes (static) and
    ``d m / d flat`` ``(q, p)`` (one compiled program: eagerly, jacfwd runs a dozen small ones)."""

    def entries(f):
        m = space.material_dict(space.flat_to_theta(f), fixed)
        return [(n, m[n]) for n in diffenv.MODELS[space.model].names if n in m and n not in space.fixed]

    def vec(f):
        # (only nuisance parameters free: no material entry, an empty vector)
        return jnp.concatenate([jnp.ravel(v) for _, v in entries(f)] or [jnp.zeros((0,), f.dtype)])

    found = entries(flat)
    return tuple(n for n, _ in found), tuple(tuple(np.shape(v)) for _, v in found), jax.jacfwd(vec)(flat)


def uncertainty(
    problem: Problem, space: ParamSpace, theta: dict, normal: tuple[float, Float[ArrayLike, "p p"]] | None = None
) -> tuple[dict, Float[np.ndarray, "p p"], dict, float, int, float]:
    """Standard errors, correlations and identifiability from the Jacobian at ``theta``.

    ``cov = s^2 (J^T J)^+`` with ``s^2 = RSS / (n - p)`` and ``J`` the Jacobian of the weighted
    residuals with respect to the natural parameters (their own units); material standard errors
    follow by the delta method (for ordered dispersion: the RGB eta from base and spread).
    Free nuisance parameters (:mod:`fitting.nuisance`) get their standard errors by name too.
    ``normal = (rss, JtJ)`` supplies them (accumulated per view by the fit) instead of forming
    ``J``. The analysis is on the column-scaled ``J^T J`` (eigen-decomposition: its eigenvalues
    are the squared singular values of the scaled ``J``).
    Returns ``(stderr_by_material_name, correlation, flags, condition_number, rank, rss)``; with
    nothing free (``p = 0``) the stderr and flags are empty, the correlation ``(0, 0)``, the
    condition number 1 and the rank 0. A parameter the images do not determine has an infinite
    standard error and a flag saying why.
    """
    fixed = space.fixed_arrays()
    # space.theta_to_flat on the host (eagerly, its ravels and concatenation compile a program each).
    dt = jax.dtypes.canonicalize_dtype(np.float64)
    parts = [np.ravel(np.asarray(theta[n], dtype=dt)) for n in space.free]
    flat0 = jax.device_put(np.concatenate(parts) if parts else np.zeros((0,), dt))
    if normal is None:
        r, J = _residual_and_jacobian(problem, space, flat0, fixed)
        r = np.asarray(r)
        J = np.asarray(J)
        rss = float(r @ r)
        JtJ = J.T @ J
    else:
        rss, JtJ = float(normal[0]), np.asarray(normal[1], dtype=np.float64)
    n_eff = problem.num_residuals
    p = JtJ.shape[0]
    labels = space.labels()
    flags: dict = {}
    if p == 0:
        return {}, np.zeros((0, 0)), flags, 1.0, 0, rss
    dof = max(n_eff - p, 1)
    s2 = rss / dof
    colnorm = np.sqrt(np.maximum(np.diag(JtJ), 0.0))
    scale_ref = max(colnorm.max(), 1e-300)
    dead = colnorm <= 1e-9 * scale_ref
    denom = np.where(dead, 1.0, colnorm)
    Hs = JtJ / np.outer(denom, denom)
    Hs[dead, :] = 0.0
    Hs[:, dead] = 0.0
    lam, V = np.linalg.eigh(0.5 * (Hs + Hs.T))
    order = np.argsort(lam)[::-1]
    sv = np.sqrt(np.maximum(lam[order], 0.0))
    vt = V[:, order].T
    smax = sv.max() if sv.size else 1.0
    live_sv = sv[sv > 0]
    cond = float(smax / live_sv.min()) if live_sv.size else math.inf
    if dead.any():
        cond = math.inf
    small = sv <= NULL_TOL * smax
    rank = int((~small).sum())
    # Pseudo-inverse on the scaled problem, back to parameter units.
    inv_s2 = np.where(small, 0.0, 1.0 / np.where(small, 1.0, sv) ** 2)
    cov_s = (vt.T * inv_s2) @ vt
    cov = s2 * cov_s / np.outer(denom, denom)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(np.where(se > 0, se, 1.0), np.where(se > 0, se, 1.0))
    theta_vals = np.asarray(flat0)
    for i, lab in enumerate(labels):
        if dead[i]:
            flags[lab] = "not determined: the images do not depend on it (zero sensitivity)"
            se[i] = math.inf
            continue
        partners = set()
        for k in np.nonzero(small)[0]:
            v = vt[k]
            if abs(v[i]) > 0.1:
                partners |= {labels[j] for j in np.nonzero(np.abs(v) > 0.1)[0] if j != i}
        if partners:
            flags[lab] = f"not determined: not separable from {sorted(partners)} (Jacobian rank {rank} < {p})"
            se[i] = math.inf
        elif se[i] > max(abs(theta_vals[i]), 1e-12) and not additive(lab):
            flags[lab] = f"poorly determined: standard error {se[i]:.3g} exceeds the value {theta_vals[i]:.3g}"
    # Delta method to the material's own parameters.
    names, m_shapes, G = _material_jacobian(space, flat0, fixed)
    G = np.asarray(G)
    finite = np.isfinite(se)
    cov_f = np.where(np.outer(finite, finite), cov, 0.0)
    var_m = np.einsum("ij,jk,ik->i", G, cov_f, G)
    inf_m = (np.abs(G[:, ~finite]) > 0).any(axis=1) if (~finite).any() else np.zeros(G.shape[0], bool)
    se_m = np.where(inf_m, np.inf, np.sqrt(np.maximum(var_m, 0.0)))
    stderr, i = {}, 0
    for n, shape in zip(names, m_shapes, strict=True):
        k = int(np.prod(shape))
        vals = se_m[i : i + k]
        stderr[n] = float(vals[0]) if shape == () else vals.tolist()
        i += k
    i = 0
    for n in space.free:  # nuisance parameters are natural parameters themselves
        k = int(np.prod(space.shapes[n]))
        if is_nuisance(n):
            stderr[n] = float(se[i]) if space.shapes[n] == () else se[i : i + k].tolist()
        i += k
    for n in space.fixed:
        stderr[n] = 0.0 if np.ndim(space.fixed[n]) == 0 else [0.0] * int(np.size(space.fixed[n]))
    return stderr, corr, flags, cond, rank, rss


def additive(label: str) -> bool:
    """Offsets (a centre, a translation, a rotation) have no scale of their own: a standard error
    larger than a value near 0 says nothing, so they get no "poorly determined" flag."""
    return label.split("[", 1)[0] in ("geometry.center", "geometry.translation", "geometry.rotation")
