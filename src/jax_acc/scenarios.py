"""Scenarios: obstacle layouts and start states (DESIGN.md section 2)."""

from __future__ import annotations

import numpy as np

__all__ = ["PAPER_BOXES", "PAPER_START_SPEED"]

#: The paper's five obstacles, rows ``[x, y, yaw, length, width]`` (yaw 0, centres, sizes).
PAPER_BOXES = np.array([
    [17.5, 6.0, 0.0, 2.5, 2.5],
    [35.0, -4.0, 0.0, 2.5, 2.5],
    [52.5, 3.0, 0.0, 2.5, 2.5],
    [70.0, -2.0, 0.0, 2.5, 2.5],
    [105.0, 0.0, 0.0, 5.0, 5.0],
])

#: The simulated operator's desired speed in the paper scenario [m/s].
PAPER_START_SPEED = 5.0
