"""The paper's mixture density network: tip position -> a mixture of K Gaussians over the joints.

Inputs are tip positions (the paper), or tip positions plus the tool pitch (the angle of the tool
axis from straight down, ``condition="pitch"``), normalised by the training set's mean and
standard deviation; outputs are
joints normalised to [-1, 1] by the joint limits. A forward pass gives, per sample, mixture
weights (softmax), means and softplus standard deviations; the loss is the negative log-likelihood
of the true joints under the mixture, computed with log-sum-exp so it never overflows.

:class:`NumpyMDN` runs the same network in numpy for the solver (a one-target prediction in tens of
microseconds, no torch dispatch overhead).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional

#: Smallest standard deviation in normalised joint units (keeps the NLL finite).
MIN_STD = 1e-4


@dataclass
class Normaliser:
    """Affine maps between SI units and the network's normalised units.

    ``x_mean``/``x_std`` (d,) for the inputs (d = 3: positions [m]; d = 4: positions and the
    pitch [rad]); ``q_lower``/``q_upper`` (n,) the joint limits.
    """

    x_mean: np.ndarray
    x_std: np.ndarray
    q_lower: np.ndarray
    q_upper: np.ndarray

    def x(self, pos: np.ndarray) -> np.ndarray:
        """Inputs (..., d) (positions [m], pitch [rad]) -> normalised network inputs (..., d)."""
        return (pos - self.x_mean) / self.x_std

    def q(self, joints: np.ndarray) -> np.ndarray:
        """Joints (..., n) -> [-1, 1] (..., n)."""
        return 2.0 * (joints - self.q_lower) / (self.q_upper - self.q_lower) - 1.0

    def q_inv(self, qn: np.ndarray) -> np.ndarray:
        """[-1, 1] (..., n) -> joints (..., n) in rad or m."""
        return self.q_lower + 0.5 * (qn + 1.0) * (self.q_upper - self.q_lower)

    def to_dict(self) -> dict[str, list[float]]:
        """Plain lists, for checkpoints."""
        return {k: [float(v) for v in getattr(self, k)] for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normaliser:
        """Inverse of :meth:`to_dict`."""
        return cls(**{k: np.asarray(d[k], dtype=float) for k in cls.__dataclass_fields__})


class MDN(nn.Module):
    """MLP (``layers`` x ``hidden``, SiLU) with a mixture-density head.

    Args:
        n_joints: output dimension n.
        k: number of Gaussians K.
        hidden, layers: width and depth of the trunk.
        in_dim: input dimension (3: a position; 4: a position and the tool pitch).
    """

    def __init__(
        self, n_joints: int, k: int = 5, hidden: int = 128, layers: int = 3, in_dim: int = 3
    ):
        super().__init__()
        self.n_joints, self.k, self.hidden, self.layers, self.in_dim = (
            n_joints, k, hidden, layers, in_dim,
        )
        mods: list[nn.Module] = []
        width = in_dim
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), nn.SiLU()]
            width = hidden
        self.trunk = nn.Sequential(*mods)
        self.head = nn.Linear(hidden, k * (1 + 2 * n_joints))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mixture parameters.

        Args:
            x: normalised inputs, shape (B, in_dim).

        Returns:
            log_pi (B, K) log mixture weights; mu (B, K, n) means; sigma (B, K, n) std (> 0),
            all in normalised joint units.
        """
        h = self.head(self.trunk(x))
        b, k, n = x.shape[0], self.k, self.n_joints
        logits = h[:, :k]
        mu = h[:, k : k + k * n].reshape(b, k, n)
        sigma = functional.softplus(h[:, k + k * n :].reshape(b, k, n)) + MIN_STD
        return functional.log_softmax(logits, dim=-1), mu, sigma

    def config(self) -> dict[str, int]:
        """Constructor arguments, for checkpoints."""
        return {
            "n_joints": self.n_joints, "k": self.k, "hidden": self.hidden,
            "layers": self.layers, "in_dim": self.in_dim,
        }


def mdn_nll(
    log_pi: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor, y: torch.Tensor
) -> torch.Tensor:
    """Mean negative log-likelihood of ``y`` (B, n) under the mixtures (log-sum-exp, stable).

    ``log_pi`` (B, K), ``mu`` and ``sigma`` (B, K, n). Returns a scalar tensor.
    """
    z = (y[:, None, :] - mu) / sigma
    log_n = -0.5 * (z * z).sum(-1) - torch.log(sigma).sum(-1) - 0.5 * mu.shape[-1] * math.log(
        2 * math.pi
    )
    return -torch.logsumexp(log_pi + log_n, dim=-1).mean()


def _silu(x: np.ndarray) -> np.ndarray:
    return x / (1.0 + np.exp(-x))


class NumpyMDN:
    """The trained network evaluated in numpy (float64), with the normaliser applied.

    Args:
        model: a trained :class:`MDN`.
        norm: its :class:`Normaliser`.
    """

    def __init__(self, model: MDN, norm: Normaliser):
        self.k = model.k
        self.n = model.n_joints
        self.in_dim = model.in_dim
        self.norm = norm
        self.weights = [
            (
                m.weight.detach().double().cpu().numpy().T.copy(),
                m.bias.detach().double().cpu().numpy(),
            )
            for m in model.modules()
            if isinstance(m, nn.Linear)
        ]

    @property
    def conditioned(self) -> bool:
        """True when the network also takes the tool pitch as input (in_dim 4)."""
        return self.in_dim == 4

    def __call__(
        self, pos: np.ndarray, pitch: np.ndarray | float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mixture weights and means in joint units.

        Args:
            pos: target positions [m], shape (B, 3).
            pitch: tool pitch [rad], shape (B,) or a scalar; required when :attr:`conditioned`,
                ignored otherwise.

        Returns:
            pi (B, K) weights summing to 1; mu (B, K, n) mode means clipped to the joint limits
            [rad or m].
        """
        x = np.asarray(pos, dtype=float)
        if self.conditioned:
            if pitch is None:
                raise ValueError("this MDN is conditioned on the tool pitch: pass pitch")
            pc = np.broadcast_to(np.asarray(pitch, dtype=float), (x.shape[0],))
            x = np.concatenate([x, pc[:, None]], axis=1)
        h = self.norm.x(x)
        for w, b in self.weights[:-1]:
            h = _silu(h @ w + b)
        w, b = self.weights[-1]
        out = h @ w + b
        k, n = self.k, self.n
        logits = out[:, :k]
        e = np.exp(logits - logits.max(axis=1, keepdims=True))
        pi = e / e.sum(axis=1, keepdims=True)
        mu = self.norm.q_inv(np.clip(out[:, k : k + k * n].reshape(-1, k, n), -1.0, 1.0))
        return pi, mu

    def predict(self, pos: np.ndarray, pitch: np.ndarray | float | None = None) -> np.ndarray:
        """The paper's prediction: the mean of the heaviest mode, shape (B, n).

        ``pos`` (B, 3) [m]; ``pitch`` (B,) or scalar [rad] for a conditioned network.
        """
        pi, mu = self(pos, pitch)
        return mu[np.arange(mu.shape[0]), pi.argmax(axis=1)]
