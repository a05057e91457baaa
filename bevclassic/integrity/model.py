"""The p_2m model (:class:`P2MModel`: standardised features -> L2-regularised logistic regression ->
optional isotonic map) and its fitting (:func:`fit_model`, :func:`logistic_fit`, :func:`isotonic_fit`, used by
``eval/fit_p2m.py``), with the slide cap that bounds it."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from .._checks import is_finite_number
from ..errors import ConfigError
from .features import FEATURES, MISSING

__all__ = ["P2MModel", "fit_model", "logistic_fit", "isotonic_fit", "slide_cap", "slide_caps", "MONOTONE",
           "SLIDE_CAP_M"]

#: sign each coefficient is held to (more margin never lowers p_2m, a longer ridge never raises it)
MONOTONE: dict[str, int] = {"slide_gap": 1, "flip_gap": 1, "rival_gap": 1, "level0_margin": 1,
                            "local_peak": 1, "along_m": -1, "coarse_gap": 1, "latest_gap": 1,
                            "latest_drop": -1}
#: see :func:`slide_cap`; a table fitted before the bound was fitted (eval/fit_p2m.py) uses this
SLIDE_CAP_M = 8.0


# -- the model --------------------------------------------------------------------------------
def _slide_cap_m(raw, where: str) -> float:
    """A table's ``slide_cap_m``: a JSON number of metres, at least 0.5 (a plateau's L / 4 m
    placements are 4 m apart, so a bound under a metre would hold every pose to almost 0)."""
    if not is_finite_number(raw) or raw < 0.5:
        raise ConfigError(f"{where}: slide_cap_m must be a number of metres >= 0.5, got {raw!r}")
    return float(raw)


@dataclass(frozen=True)
class P2MModel:
    """Standardised features -> logistic regression -> (optional) isotonic map, as a table."""

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float
    iso_x: np.ndarray | None = None
    iso_y: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    #: the range each feature took in the tuning data: inputs are clipped to it, so a linear
    #: model never extrapolates (a perfect score 1.0 beyond every tuning sample is no proof)
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    #: the constant of :func:`slide_cap`, chosen with the table on the same tuning rows
    slide_cap_m: float = SLIDE_CAP_M

    def logistic(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, float)
        if self.lo is not None:
            X = np.clip(X, self.lo, self.hi)
        z = ((X - self.mean) / self.scale) @ self.coef + self.intercept
        return 1.0 / (1.0 + np.exp(-np.clip(z, -40.0, 40.0)))

    def predict(self, X: np.ndarray) -> np.ndarray:
        p = self.logistic(np.atleast_2d(X))
        if self.iso_x is not None:
            p = np.interp(p, self.iso_x, self.iso_y)
        return np.clip(p, 0.0, 1.0)

    def p(self, features: Mapping[str, float]) -> float:
        return float(self.predict(np.array([[float(features[k]) for k in self.features]]))[0])

    def p_bounded(self, features: Mapping[str, float]) -> float:
        """:meth:`p` bounded by :func:`slide_cap` at this table's constant: the answer's
        probability before the hypotheses' rules (:func:`assess`)."""
        return min(self.p(features), slide_cap(features, self.slide_cap_m))

    def bounded(self, X: np.ndarray) -> np.ndarray:
        """:meth:`p_bounded` of each row of ``X`` (columns in ``features`` order; a table without
        ``along_m`` among its features is not bounded)."""
        X = np.atleast_2d(np.asarray(X, float))
        p = self.predict(X)
        if "along_m" not in self.features:
            return p
        return np.minimum(p, slide_caps(X[:, self.features.index("along_m")], self.slide_cap_m))

    def to_dict(self) -> dict:
        out = {"features": list(self.features), "mean": self.mean.tolist(), "scale": self.scale.tolist(),
               "coef": self.coef.tolist(), "intercept": float(self.intercept),
               "isotonic": (None if self.iso_x is None else
                            {"x": self.iso_x.tolist(), "y": self.iso_y.tolist()}),
               "missing": {k: MISSING[k] for k in self.features if k in MISSING},
               "range": None if self.lo is None else {"lo": self.lo.tolist(), "hi": self.hi.tolist()},
               "slide_cap_m": float(self.slide_cap_m)}
        out.update(meta=self.meta)
        return out

    @classmethod
    def from_dict(cls, d: Mapping, *, where: str = "table") -> "P2MModel":
        try:
            feats = tuple(d["features"])
            unknown = [f for f in feats if f not in FEATURES]
            if unknown:
                raise ConfigError(f"{where}: unknown features {unknown} (this code knows {list(FEATURES)})")
            iso, rng = d.get("isotonic"), d.get("range")
            m = cls(feats, np.asarray(d["mean"], float), np.asarray(d["scale"], float),
                    np.asarray(d["coef"], float), float(d["intercept"]),
                    None if iso is None else np.asarray(iso["x"], float),
                    None if iso is None else np.asarray(iso["y"], float), dict(d.get("meta") or {}),
                    None if rng is None else np.asarray(rng["lo"], float),
                    None if rng is None else np.asarray(rng["hi"], float),
                    _slide_cap_m(d.get("slide_cap_m", SLIDE_CAP_M), where))
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, ConfigError):
                raise
            if isinstance(e, KeyError):
                raise ConfigError(f"{where}: malformed p_2m table: no key {e.args[0]!r}") from None
            raise ConfigError(f"{where}: malformed p_2m table ({type(e).__name__}: {e})") from None
        _check_arrays(m, d, where)
        cv = m.meta.get("cv")
        fitted = cv.get("slide_cap_m") if isinstance(cv, Mapping) else None
        if fitted is not None and fitted != m.slide_cap_m:
            # the fit's record beside the value used: a hand edit of one of them would go unseen
            raise ConfigError(f"{where}: slide_cap_m {m.slide_cap_m:g} is not the fitted "
                              f"meta.cv.slide_cap_m {fitted!r}")
        return m


def _check_arrays(m: "P2MModel", d: Mapping, where: str) -> None:
    """What the table's numbers must be for a p_2m in [0, 1] from every input, and for the one the fit
    calibrated: refused at load, before a sample is localized."""
    k = len(m.features)
    if len(set(m.features)) != k:
        twice = sorted({f for f in m.features if m.features.count(f) > 1})
        raise ConfigError(f"{where}: features listed twice: {twice}")
    named = {"mean": m.mean, "scale": m.scale, "coef": m.coef}
    if m.lo is not None:
        named.update({"range.lo": m.lo, "range.hi": m.hi})
    for key, a in named.items():
        if a.shape != (k,):
            raise ConfigError(f"{where}: {key} needs {k} values (one per feature), got {a.size}")
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"{where}: {key} holds a value that is not a finite number")
    if not np.isfinite(m.intercept):
        raise ConfigError(f"{where}: intercept must be a finite number, got {m.intercept!r}")
    if np.any(m.scale <= 0.0):
        raise ConfigError(f"{where}: scale must be > 0 for every feature")
    if m.lo is not None and np.any(m.lo > m.hi):
        raise ConfigError(f"{where}: range.lo above range.hi")
    if m.iso_x is not None:
        x, y = m.iso_x, m.iso_y
        if x.ndim != 1 or x.shape != y.shape or len(x) < 2:
            raise ConfigError(f"{where}: isotonic.x and isotonic.y need as many values, at least 2")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(np.diff(x) > 0)
                and np.all(np.diff(y) >= 0) and y[0] >= 0.0 and y[-1] <= 1.0):
            raise ConfigError(f"{where}: isotonic needs x strictly increasing and y non-decreasing in [0, 1]")
    # the neutral value of a feature an alignment lacks, as the fit took it: another one here is another model
    for f, v in (d.get("missing") or {}).items():
        if f in MISSING and v != MISSING[f]:
            raise ConfigError(f"{where}: missing.{f} is {v!r} but this code's neutral value is {MISSING[f]!r}; "
                              "refit the table (eval/fit_p2m.py)")


def logistic_fit(Z: np.ndarray, y: np.ndarray, w: np.ndarray, l2: float,
                  bounds=None) -> tuple[np.ndarray, float]:
    from scipy.optimize import minimize

    n, k = Z.shape

    def loss(theta):
        z = Z @ theta[:k] + theta[k]
        # log(1 + e^z) - y z, stably
        ll = np.logaddexp(0.0, z) - y * z
        p = 1.0 / (1.0 + np.exp(-np.clip(z, -40, 40)))
        g = w * (p - y)
        val = float((w * ll).sum() / w.sum() + 0.5 * l2 * theta[:k] @ theta[:k])
        grad = np.concatenate([Z.T @ g / w.sum() + l2 * theta[:k], [g.sum() / w.sum()]])
        return val, grad

    res = minimize(loss, np.zeros(k + 1), jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": 2000})
    return res.x[:k], float(res.x[k])


def isotonic_fit(p: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Knots of the increasing step function that best fits y against p (ties pooled).

    One pseudo-hit at p = 0 and one pseudo-miss at p = 1 keep the end blocks off exactly 0
    and 1: a finite tuning set never shows that a pose cannot be right (or wrong).
    """
    from scipy.optimize import isotonic_regression

    p = np.r_[0.0, np.asarray(p, float), 1.0]
    y = np.r_[1.0, np.asarray(y, float), 0.0]
    order = np.argsort(p, kind="stable")
    ps, ys = p[order], y[order].astype(float)
    # pool equal p first so that a tie never gets two values
    ux, inv = np.unique(ps, return_inverse=True)
    cnt = np.bincount(inv).astype(float)
    ym = np.bincount(inv, weights=ys) / cnt
    fit = isotonic_regression(ym, weights=cnt, increasing=True).x
    # knots at the ends of each constant block, and the block values
    keep = np.r_[True, np.diff(fit) != 0] | np.r_[np.diff(fit) != 0, True]
    x, v = ux[keep], fit[keep]
    return x, v


def fit_model(X: np.ndarray, y: np.ndarray, *, features: Sequence[str] = FEATURES, l2: float = 1e-2,
              isotonic: np.ndarray | None = None, meta: Mapping | None = None,
              slide_cap_m: float = SLIDE_CAP_M) -> P2MModel:
    """Fit the table on features ``X`` (n, k) and labels ``y`` (within 2 m).

    ``isotonic``: out-of-fold logistic probabilities of the same samples; when given, an
    isotonic map from those to ``y`` follows the logistic model (cross-fitted, so the
    recalibration does not learn the logistic model's in-sample optimism).
    """
    X, y = np.asarray(X, float), np.asarray(y, float)
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    Z = (X - mean) / scale
    bounds = [((0.0, None) if MONOTONE.get(f) == 1 else (None, 0.0) if MONOTONE.get(f) == -1 else (None, None))
              for f in features] + [(None, None)]
    coef, b = logistic_fit(Z, y, np.ones(len(y)), l2, bounds)
    ix = iy = None
    if isotonic is not None:
        ix, iy = isotonic_fit(np.asarray(isotonic, float), y)
    return P2MModel(tuple(features), mean, scale, coef, b, ix, iy, dict(meta or {}), X.min(axis=0), X.max(axis=0),
                    float(slide_cap_m))


def slide_cap(features: Mapping[str, float], cap_m: float = SLIDE_CAP_M) -> float:
    """Upper bound of p_2m from how far the score stays at its peak along the heading.

    ``along_m`` is the rms along-heading spread of the placements scoring within 0.03 of the
    peak; for a plateau of length L it is L / sqrt(12). A pose on such a plateau is one of
    about L / 4 m equally good placements (a 2 m radius covers 4 m of it), so it cannot be
    more probable than ``cap_m / L``. The fitted tables barely use ``along_m`` (long plateaus
    are rare on the tuning seeds), so a road the query sees as uniform needs this rule.
    ``cap_m`` is the table's ``slide_cap_m``, chosen by eval/fit_p2m.py on the tuning rows
    out of fold: the smallest constant whose calibration is as good as the best one's.
    """
    length = 2.0 * math.sqrt(3.0) * max(float(features.get("along_m", 0.0)), 1e-6)
    return min(1.0, cap_m / length)


def slide_caps(along_m, cap_m: float = SLIDE_CAP_M) -> np.ndarray:
    """:func:`slide_cap` of each value of ``along_m`` (an array of rows)."""
    return np.array([slide_cap({"along_m": float(a)}, cap_m) for a in np.ravel(along_m)])
