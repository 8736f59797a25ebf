"""Reference decompositions scored beside ours: Grosse-style colour Retinex, constant reflectance.

Colour Retinex (Grosse et al. 2009, after Land & McCann and Funt et al.): an image gradient
between two neighbouring object pixels is attributed to reflectance when the log-gray
gradient exceeds `threshold_gray` or the chromaticity (`rgb / (r + g + b)`) gradient's norm
exceeds `threshold_color`; every other gradient is shading. Log-gray reflectance is then the
least-squares integration of the reflectance gradients over the mask (a Poisson equation on
the mask's 4-neighbour graph, factorised once per mask so a threshold sweep is cheap), shading
is gray / reflectance and the colour reflectance is image / shading. Like Grosse's code the
image is floored before the logs (here at 1e-3 of the object's brightest gray value).

Constant reflectance: R = 1, S = the image — the score of explaining everything by shading.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float

FLOOR = 1e-3


def _edges(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-index pairs (p, q) of horizontally and vertically adjacent mask pixels."""
    index = np.full(mask.shape, -1, dtype=np.int64)
    index[mask] = np.arange(int(mask.sum()))
    pairs = []
    for a, b in ((index[:, :-1], index[:, 1:]), (index[:-1, :], index[1:, :])):
        keep = (a >= 0) & (b >= 0)
        pairs.append(np.stack([a[keep], b[keep]], axis=1))
    pq = np.concatenate(pairs)
    return pq[:, 0], pq[:, 1]


class Retinex:
    """Colour Retinex of one image (module notes); `__call__(t_gray, t_color)` → (R, S)."""

    def __init__(self, image: Float[np.ndarray, "H W 3"], mask: Bool[np.ndarray, "H W"]):
        import scipy.sparse as sp
        from scipy.sparse.linalg import factorized

        self.mask = mask
        image = np.asarray(image, dtype=np.float64)
        floor = FLOOR * max(float(image.mean(2)[mask].max()), np.finfo(np.float64).tiny)
        self.image = np.maximum(image, floor)
        self.gray = self.image.mean(2)
        self.p, self.q = _edges(mask)
        log_gray = np.log(self.gray[mask])
        chroma = (self.image / self.image.sum(2, keepdims=True))[mask]
        self.d_gray = log_gray[self.q] - log_gray[self.p]
        self.d_color = np.linalg.norm(chroma[self.q] - chroma[self.p], axis=1)
        n = int(mask.sum())
        e = len(self.p)
        # D x = gradient, one row per edge; normal equations DᵀD + εI (ε fixes each
        # component's free constant, which the scale-invariant score ignores anyway).
        D = sp.csr_matrix(
            (np.r_[np.ones(e), -np.ones(e)], (np.r_[np.arange(e), np.arange(e)], np.r_[self.q, self.p])),
            shape=(e, n),
        )
        self.D = D
        self.solve = factorized((D.T @ D + 1e-8 * sp.identity(n)).tocsc())

    def __call__(
        self, threshold_gray: float, threshold_color: float, log_shading: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(reflectance `[H, W, 3]`, shading `[H, W, 3]` gray in all channels), 0 off the mask.

        `log_shading` (`[H, W]`, log gray shading of a model) turns Retinex into a refinement
        of that model: a gradient is then classified on the residual `∇log I − ∇log S_model`,
        and reflectance gradients keep the model's shading gradient instead of none, so the
        shading is the model's wherever the image has a reflectance edge and the image's
        everywhere else. Without it, this is plain Retinex (a model of constant shading).
        """
        d_model = 0.0 if log_shading is None else log_shading[self.mask][self.q] - log_shading[self.mask][self.p]
        residual = self.d_gray - d_model
        keep = (np.abs(residual) > threshold_gray) | (self.d_color > threshold_color)
        log_refl = self.solve(self.D.T @ np.where(keep, residual, 0.0))
        shading = np.zeros(self.mask.shape)
        shading[self.mask] = self.gray[self.mask] / np.exp(log_refl)
        reflectance = np.where(
            self.mask[..., None], self.image / np.maximum(shading, 1e-300)[..., None], 0.0
        )
        return reflectance, np.repeat(shading[..., None], 3, axis=2)


def constant_reflectance(
    image: Float[np.ndarray, "H W 3"], mask: Bool[np.ndarray, "H W"]
) -> tuple[np.ndarray, np.ndarray]:
    """R = 1 on the mask, S = the image."""
    m = mask[..., None].astype(np.float64)
    return np.broadcast_to(m, image.shape).copy(), np.asarray(image, dtype=np.float64) * m
