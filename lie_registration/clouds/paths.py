"""
Planar paths for simulated vehicles: polylines with circular fillets.

A ``Path`` runs through 2-D nodes (street intersections) along straight
segments joined by circular arcs of a fixed radius at every corner, so the
heading is continuous and the curvature piecewise constant (0 on
straights, +-1/radius in turns): a vehicle driving it at constant speed
``v`` turns at the yaw rate ``v / radius``.  A closed path repeats with
its length as period, so a drive along it revisits its start once a lap.

Each piece is ``(x0, y0, heading0, curvature, length)``; at arc length
``u`` into a piece the heading is ``heading0 + curvature u`` and the
position is, for ``curvature k != 0``::

    x = x0 + (sin(h0 + k u) - sin h0) / k,  y = y0 - (cos(h0 + k u) - cos h0) / k

and ``x0 + u cos h0, y0 + u sin h0`` on a straight.  Everything is
vectorized over the arc lengths asked for.
"""

from typing import Tuple

import numpy as np

from lie_registration.errors import LieRegistrationError
# Below this turn angle (rad) a node is a straight pass-through.
STRAIGHT_TURN = 1e-9


class PathError(LieRegistrationError, ValueError):
    """The nodes or the radius cannot make a filleted path."""


class Path:
    """
    A filleted polyline through ``nodes`` (K, 2); ``closed`` joins the end.

    The fillet at a corner of turn angle ``a`` starts ``radius tan(|a|/2)``
    before the node; legs too short for their two fillets are an error.
    A closed path starts at ``nodes[0]``, which should be a pass-through
    (the middle of a street), so that arc length 0 is on a straight.
    """

    def __init__(self, nodes, radius: float = 12.0, closed: bool = True):
        """Build the pieces; raises PathError on a degenerate polyline."""
        pts = np.asarray(nodes, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise PathError(f"nodes must have shape (K >= 2, 2), got "
                            f"{pts.shape}")
        if not radius > 0:
            raise PathError(f"radius must be > 0, got {radius}")
        self.closed = bool(closed)
        self.radius = float(radius)
        loop = np.vstack([pts, pts[:1]]) if closed else pts
        legs = np.diff(loop, axis=0)
        lengths = np.linalg.norm(legs, axis=1)
        if np.any(lengths <= 0):
            raise PathError("nodes has two equal consecutive nodes")
        heading = np.arctan2(legs[:, 1], legs[:, 0])
        # Turn at each interior node (and at node 0 of a closed path).
        nxt = np.roll(heading, -1) if closed else heading[1:]
        turn = np.angle(np.exp(1j * (nxt - heading[:len(nxt)])))
        cut = radius * np.tan(np.abs(turn) / 2.0)
        cut[np.abs(turn) < STRAIGHT_TURN] = 0.0
        # The fillet at the end of leg i (its node i + 1) is cut[i].
        if closed:
            before, after = np.roll(cut, 1), cut
        else:
            before = np.concatenate([[0.0], cut])
            after = np.concatenate([cut, [0.0]])
        straight = lengths - before - after
        if np.any(straight < -1e-9):
            bad = int(np.argmin(straight))
            raise PathError(f"leg {bad} ({lengths[bad]:.3g} m) is too short "
                            f"for fillets of radius {radius} m")
        pieces = []
        for i in range(len(legs)):
            unit = legs[i] / lengths[i]
            start = loop[i] + unit * before[i]
            pieces.append((start[0], start[1], heading[i], 0.0,
                           max(straight[i], 0.0)))
            if i < len(turn) and cut[i] > 0.0:
                end = loop[i + 1] - unit * after[i]
                k = np.sign(turn[i]) / radius
                pieces.append((end[0], end[1], heading[i], k,
                               abs(turn[i]) * radius))
        table = np.array([p for p in pieces if p[4] > 0.0])
        self._pieces = table
        self._starts = np.concatenate([[0.0], np.cumsum(table[:, 4])])
        self.length = float(self._starts[-1])

    def evaluate(self, s) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return (xy (n, 2), heading (n,), curvature (n,)) at arc lengths s.

        On a closed path s is taken modulo the length; on an open one it is
        clipped to [0, length].
        """
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        s = np.mod(s, self.length) if self.closed else \
            np.clip(s, 0.0, self.length)
        idx = np.clip(np.searchsorted(self._starts, s, side="right") - 1,
                      0, len(self._pieces) - 1)
        x0, y0, h0, k, _ = self._pieces[idx].T
        u = s - self._starts[idx]
        h = h0 + k * u
        turning = k != 0.0
        safe = np.where(turning, k, 1.0)
        dx = np.where(turning, (np.sin(h) - np.sin(h0)) / safe,
                      u * np.cos(h0))
        dy = np.where(turning, -(np.cos(h) - np.cos(h0)) / safe,
                      u * np.sin(h0))
        return np.stack([x0 + dx, y0 + dy], axis=1), h, k
