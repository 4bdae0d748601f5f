"""Group robots into N_c groups by position (deterministic k-means), one group per AP."""

from __future__ import annotations

import numpy as np


def group_robots(positions: np.ndarray, n_groups: int, iterations: int = 50) -> np.ndarray:
    """Assign each robot (row of `positions`) a group in 0..n_groups-1; same input, same answer.

    k-means with farthest-point initialisation from the robot nearest the origin (no randomness);
    groups are then numbered by their centroid (x, then y) so AP 0 gets the westmost group.
    Every group gets at least one robot while there are at least as many robots as groups.
    """
    pts = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    n = len(pts)
    k = max(1, min(n_groups, n))
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    first = int(np.lexsort((pts[:, 1], pts[:, 0]))[0])
    centres = [pts[first]]
    for _ in range(k - 1):
        d = np.min([np.sum((pts - c) ** 2, axis=1) for c in centres], axis=0)
        centres.append(pts[int(np.argmax(d))])
    c = np.array(centres)
    labels = np.zeros(n, dtype=np.int64)
    for _ in range(iterations):
        d = np.sum((pts[:, None, :] - c[None, :, :]) ** 2, axis=2)
        new = np.argmin(d, axis=1)
        for g in range(k):  # an empty group takes the robot farthest from its own centre
            if not np.any(new == g):
                far = int(np.argmax(d[np.arange(n), new]))
                new[far] = g
        if np.array_equal(new, labels) and _ > 0:
            break
        labels = new
        c = np.array([pts[labels == g].mean(axis=0) for g in range(k)])
    order = np.lexsort((c[:, 1], c[:, 0]))
    rank = np.empty(k, dtype=np.int64)
    rank[order] = np.arange(k)
    return rank[labels]
