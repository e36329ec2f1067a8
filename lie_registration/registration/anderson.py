"""
Anderson acceleration of the associate-and-estimate iteration.

One outer iteration is a map G: theta -> theta' (associate under theta, one
ML step on those pairs).  Its fixed point is the registration; plain
iteration converges linearly with the factor 1 - A/H, where A is the
stiffness left after re-association (uncertainty.py): 0.1-0.4 of H on
noisy surfaces, so ICP-like loops creep (30-50 iterations) and stop on
"small change" while still several changes away from the fixed point.

Anderson acceleration (type II, memory m; Walker & Ni 2011; for ICP,
Pavlov et al. 2018, "AA-ICP") extrapolates from the last m iterates:
with residuals f_k = G(x_k) - x_k, ``gamma = argmin |f_k - dF gamma|`` and
``x_{k+1} = G(x_k) - dG gamma``.  Coordinates are a chart at a reference
estimate, ``x = (log(R R0^T) L, t, s L)`` with L the source's RMS radius
so that the three blocks are lengths of comparable size.  Safeguards: the
extrapolated step is taken only while it is at most ``max_ratio`` times the
plain step (else the history restarts from the plain step).
"""

from typing import List, Optional

import numpy as np

from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate


class Anderson:
    """Accelerate a sequence of (x_k, G(x_k)) estimate pairs."""

    def __init__(self, reference: SimilarityEstimate, radius: float,
                 memory: int = 4, max_ratio: float = 10.0):
        """Chart at ``reference``; ``radius`` (m) scales rotation and scale."""
        self.r0 = reference.rotation
        self.radius = max(float(radius), 1e-12)
        self.memory = memory
        self.max_ratio = max_ratio
        self.model = reference.model
        self._x: List[np.ndarray] = []
        self._g: List[np.ndarray] = []

    def _chart(self, est: SimilarityEstimate) -> np.ndarray:
        w = so3.log(est.rotation @ self.r0.T)
        return np.concatenate([w * self.radius, est.translation,
                               [est.scale * self.radius]])

    def _estimate(self, x: np.ndarray) -> SimilarityEstimate:
        return SimilarityEstimate(
            rotation=so3.exp(x[:3] / self.radius) @ self.r0,
            translation=x[3:6].copy(), scale=float(x[6] / self.radius),
            model=self.model)

    def step(self, current: SimilarityEstimate, mapped: SimilarityEstimate
             ) -> Optional[SimilarityEstimate]:
        """
        Return the accelerated next estimate, or None to take ``mapped``.

        ``current`` is x_k, ``mapped`` is G(x_k) (the plain step).
        """
        x, g = self._chart(current), self._chart(mapped)
        self._x.append(x)
        self._g.append(g)
        if len(self._x) > self.memory + 1:
            self._x.pop(0)
            self._g.pop(0)
        if len(self._x) < 2:
            return None
        f = [gi - xi for gi, xi in zip(self._g, self._x)]
        d_f = np.stack([f[i + 1] - f[i] for i in range(len(f) - 1)], 1)
        d_g = np.stack([self._g[i + 1] - self._g[i]
                        for i in range(len(f) - 1)], 1)
        gamma, *_ = np.linalg.lstsq(d_f, f[-1], rcond=None)
        x_new = g - d_g @ gamma
        plain = np.linalg.norm(f[-1])
        if not (np.all(np.isfinite(x_new)) and x_new[6] > 0
                and np.linalg.norm(x_new - x) <= self.max_ratio * plain
                + 1e-300):
            self.reset()
            return None
        return self._estimate(x_new)

    def reset(self) -> None:
        """Forget the history (after a step that was not taken)."""
        self._x.clear()
        self._g.clear()
