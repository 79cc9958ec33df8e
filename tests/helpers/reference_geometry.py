"""Rectangle geometry in plain numpy, by sampling: the independent reference of the metrics.

Boxes are ``[x, y, yaw, length, width]`` (centre, heading [rad], extents [m]). Nothing here
shares code with ``jax_acc.sim.metrics`` (which uses the separating-axis test and exact
segment distances): the reference samples the boundaries instead.
"""

from __future__ import annotations

import numpy as np


def boundary_points(box, n=100):
  """(4 n, 2) points spaced along a rectangle's boundary, ``n`` per edge (numpy)."""
  x, y, yaw, length, width = box
  t = np.linspace(0.0, 1.0, n, endpoint=False)
  hl, hw = length / 2, width / 2
  edges = [
    np.stack([hl * np.ones_like(t), -hw + 2 * hw * t]),
    np.stack([hl - 2 * hl * t, hw * np.ones_like(t)]),
    np.stack([-hl * np.ones_like(t), hw - 2 * hw * t]),
    np.stack([-hl + 2 * hl * t, -hw * np.ones_like(t)]),
  ]
  local = np.concatenate(edges, axis=1)
  c, s = np.cos(yaw), np.sin(yaw)
  return np.stack([x + c * local[0] - s * local[1], y + s * local[0] + c * local[1]], -1)


def inside(points, box):
  """(...) whether each point (..., 2) lies inside the rectangle ``box`` (closed)."""
  x, y, yaw, length, width = box
  c, s = np.cos(yaw), np.sin(yaw)
  dx, dy = points[..., 0] - x, points[..., 1] - y
  u, w = c * dx + s * dy, -s * dx + c * dy
  return (np.abs(u) <= length / 2) & (np.abs(w) <= width / 2)


def sampled_gap(a, b, n=100):
  """(distance, overlap) of rectangles ``a`` and ``b`` by sampling their boundaries.

  ``distance`` is the closest pair of boundary samples (it overestimates the true distance by
  at most the sample spacing, max(length, width) / n); ``overlap`` holds when a sample of one
  lies inside the other or one's centre lies inside the other.
  """
  pa, pb = boundary_points(a, n), boundary_points(b, n)
  distance = float(np.min(np.linalg.norm(pa[:, None] - pb[None], axis=-1)))
  nested = bool(inside(np.asarray(b[:2]), a) or inside(np.asarray(a[:2]), b))
  crossing = bool(inside(pa, b).any() or inside(pb, a).any())
  return distance, nested or crossing
