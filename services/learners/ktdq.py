"""KTD-Q: Kalman Temporal Differences for Q-learning (section 2.7.6; Geist & Pietquin 2010).

The parameters theta of Q(s, a) = theta^T f(s, a) are a random vector with mean theta_hat
and covariance P, tracked by an unscented Kalman filter whose observation of a transition
(s, a, r, s') is the reward, predicted by
  g(theta) = theta^T f(s, a) - gamma * max_b theta^T f(s', b)     (theta^T f(s, a) if terminal).
Per transition:
  P <- P + P_n                                     (process noise: the target is non-stationary)
  sigma points  X_0 = theta_hat,  X_{+-i} = theta_hat +- (sqrt((n + lambda) P))_i
  weights       w_0 = lambda / (n + lambda),  w_i = 1 / (2 (n + lambda))
  r_hat = sum_j w_j g(X_j)
  P_tr  = sum_j w_j (X_j - theta_hat)(g(X_j) - r_hat)
  P_r   = sum_j w_j (g(X_j) - r_hat)^2 + P_v      (observation noise)
  K = P_tr / P_r;  theta_hat <- theta_hat + K (r - r_hat);  P <- P - K P_r K^T
P is kept symmetric positive definite (symmetrised, with a small floor on its eigenvalues).
"""
from __future__ import annotations

import numpy as np

from services.learners.q_learning import LinearQ


class KTDQ(LinearQ):
    def __init__(self, dim: int, gamma: float = 0.95, prior_variance: float = 10.0,
                 process_noise: float = 1e-3, observation_noise: float = 1.0, kappa: float = 0.0,
                 epsilon: float = 0.1, min_eigenvalue: float = 1e-9):
        super().__init__(dim, gamma, epsilon)  # theta is the mean theta_hat
        self.P = np.eye(dim) * prior_variance
        self.process_noise = process_noise
        self.observation_noise = observation_noise
        self.lam = kappa  # the unscented transform's lambda (kappa in Julier & Uhlmann)
        self.min_eigenvalue = min_eigenvalue

    def sigma_points(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.theta)
        root = np.linalg.cholesky((n + self.lam) * self.P)  # columns are the directions
        points = np.vstack([self.theta, self.theta + root.T, self.theta - root.T])
        weights = np.full(2 * n + 1, 1.0 / (2 * (n + self.lam)))
        weights[0] = self.lam / (n + self.lam)
        return points, weights

    def observe(self, points: np.ndarray, features: np.ndarray, next_features: np.ndarray | None) -> np.ndarray:
        """g(X_j) for every sigma point."""
        predicted = points @ features
        if next_features is None or len(next_features) == 0:
            return predicted
        return predicted - self.gamma * (points @ next_features.T).max(axis=1)

    def update(self, features: np.ndarray, reward: float, next_features: np.ndarray | None) -> float:
        """One transition; returns the innovation r - r_hat."""
        self.P = self.P + np.eye(len(self.theta)) * self.process_noise
        points, weights = self.sigma_points()
        observed = self.observe(points, features, next_features)
        r_hat = float(weights @ observed)
        deviations = observed - r_hat
        P_tr = (weights * deviations) @ (points - self.theta)
        P_r = float(weights @ deviations**2) + self.observation_noise
        gain = P_tr / P_r
        innovation = reward - r_hat
        self.theta = self.theta + gain * innovation
        self.P = self.P - P_r * np.outer(gain, gain)
        self._keep_positive_definite()
        return innovation

    def _keep_positive_definite(self) -> None:
        self.P = (self.P + self.P.T) / 2
        eigenvalues, vectors = np.linalg.eigh(self.P)
        if eigenvalues.min() < self.min_eigenvalue:
            self.P = (vectors * np.maximum(eigenvalues, self.min_eigenvalue)) @ vectors.T
