"""How far an estimated trajectory is from the truth: absolute trajectory error and relative drift.

Both trajectories are (N, 4, 4) float64 poses T_world_base of the same N instants, each in its
own world frame (an odometry's frame is where it started). The two numbers the odometry
benchmark reports (bench/odometry.py, docs/odometry.md):

- absolute trajectory error (ATE): the RMSE (m) of the positions after the rigid motion that best
  lays the estimate on the truth (Umeyama / Horn, no scale), as TUM's and evo's tools compute it;
- relative drift over a path length L (KITTI's relative translation error, at one length): for
  every start i, the pose L metres of true path later, j; the translation error of the estimated
  motion i -> j against the true one, over L, in percent, averaged over the starts.

Pure numpy, no files.
"""

from __future__ import annotations

import numpy as np


def align_rigid(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(4, 4) rigid motion T minimising sum |T p_est - p_true|^2 over positions (N, 3) each."""
    p, q = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    mp, mq = p.mean(axis=0), q.mean(axis=0)
    U, _, Vt = np.linalg.svd((q - mq).T @ (p - mp))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mq - R @ mp
    return T


def absolute_trajectory_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    """ATE (m): position RMSE of estimate (N, 4, 4) against truth (N, 4, 4) after rigid alignment."""
    est, gt = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    if est.shape != gt.shape or est.ndim != 3 or est.shape[0] < 2:
        raise ValueError(f"two (N >= 2, 4, 4) trajectories needed, got {est.shape} and {gt.shape}")
    T = align_rigid(est[:, :3, 3], gt[:, :3, 3])
    aligned = est[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    return float(np.sqrt(np.mean(np.sum((aligned - gt[:, :3, 3]) ** 2, axis=1))))


def path_length(truth: np.ndarray) -> np.ndarray:
    """(N,) metres of path driven up to each pose of truth (N, 4, 4)."""
    steps = np.linalg.norm(np.diff(np.asarray(truth)[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def relative_drift_percent(estimate: np.ndarray, truth: np.ndarray, length_m: float = 100.0, step: int = 1) -> float:
    """Mean translation error (%) of the estimated motion over `length_m` of true path, from every
    `step`-th pose. Raises ValueError when the path is shorter than length_m."""
    est, gt = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    if est.shape != gt.shape:
        raise ValueError(f"trajectories differ in shape: {est.shape} and {gt.shape}")
    dist = path_length(gt)
    if dist[-1] < length_m:
        raise ValueError(f"the path is {dist[-1]:.1f} m, shorter than the {length_m:.0f} m of the drift measure")
    errors = []
    for i in range(0, len(gt), max(1, step)):
        j = int(np.searchsorted(dist, dist[i] + length_m))
        if j >= len(gt):
            break
        true_motion = np.linalg.inv(gt[i]) @ gt[j]
        est_motion = np.linalg.inv(est[i]) @ est[j]
        error = np.linalg.inv(true_motion) @ est_motion
        errors.append(np.linalg.norm(error[:3, 3]) / (dist[j] - dist[i]))
    return 100.0 * float(np.mean(errors))
