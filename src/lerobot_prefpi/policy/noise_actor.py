"""DSRL's noise actor: a small policy over the initial noise a frozen diffusion policy samples from.

DSRL (Wagenmaker et al. 2025, "Steering Your Diffusion Policy with Latent Space Reinforcement Learning") leaves the
diffusion policy's weights as they are. It learns instead which initial noise ``w`` the sampler starts from, for each
observation, so that the chunk the policy decodes, ``a = pi_dp(s, w)``, is one a critic rates higher. The actor here
reads the observation features the denoiser is conditioned on: the policy's own inputs (normalised state, environment
state, camera embeddings, with their history). It gives the noise through a tanh-squashed Gaussian bounded by
``magnitude`` (the reference code's ``action_magnitude``):

    u ~ N(mu(s), sigma(s)^2),      w = magnitude * tanh(u),      w: (B, horizon, action_dim)

Its hidden layers are Linear -> LayerNorm -> Tanh, as in the DSRL authors' runs (``ajwagen/dsrl``'s ``train_dsrl.py``:
``activation_fn=Tanh``, ``post_linear_modules=[LayerNorm]``). The mean head starts at 0 and the log-std head at 0, so
an untrained actor draws noise close to N(0, I): the base policy's own samples.

The actor lives in the policy's state dict (``diffusion.noise_actor.*``) and its shape in
``PrefPIConfig.noise_actor``. A checkpoint therefore carries it to ``lerobot-eval`` and every other LeRobot pipeline:
each new action chunk starts from the actor's noise (``backbones/diffusion.py``). The steering driver trains it with
``--method=dsrl`` (``steering/dsrl.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


@dataclass
class NoiseActorConfig:
    """The noise actor's shape (saved in the policy's config; its weights are in the policy's state dict).

    Attributes:
        feature_dim: size of the observation features it reads (the denoiser's conditioning, without the preference
            condition).
        horizon / action_dim: the noise's shape, the sampler's (horizon, action_dim).
        hidden_dim / layers: its MLP.
        magnitude: the noise's bound, |w| < magnitude per entry.
        deterministic: deploy ``magnitude * tanh(mu(s))`` (DSRL's deterministic evaluation) instead of sampling.
    """

    feature_dim: int
    horizon: int
    action_dim: int
    hidden_dim: int = 256
    layers: int = 2
    magnitude: float = 1.5
    deterministic: bool = False

    def __post_init__(self) -> None:
        for name in ("feature_dim", "horizon", "action_dim", "hidden_dim", "layers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"`noise_actor.{name}` must be an integer >= 1, got {value!r}.")
        m = self.magnitude
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not math.isfinite(m) or m <= 0:
            raise ValueError(f"`noise_actor.magnitude` must be a finite number > 0, got {m!r}.")
        if not isinstance(self.deterministic, bool):
            raise ValueError(f"`noise_actor.deterministic` must be true or false, got {self.deterministic!r}.")

    @property
    def noise_dim(self) -> int:
        return self.horizon * self.action_dim


def mlp(inputs: int, hidden: int, layers: int) -> nn.Sequential:
    """``layers`` blocks of Linear -> LayerNorm -> Tanh (the DSRL reference's hidden layers)."""
    blocks: list[nn.Module] = []
    width = inputs
    for _ in range(layers):
        blocks += [nn.Linear(width, hidden), nn.LayerNorm(hidden), nn.Tanh()]
        width = hidden
    return nn.Sequential(*blocks)


class NoiseActor(nn.Module):
    """features (B, feature_dim) -> noise (B, horizon, action_dim); standardised by buffers the trainer sets."""

    def __init__(self, config: NoiseActorConfig):
        super().__init__()
        self.config = config
        self.register_buffer("feature_mean", torch.zeros(config.feature_dim))
        self.register_buffer("feature_scale", torch.ones(config.feature_dim))
        self.body = mlp(config.feature_dim, config.hidden_dim, config.layers)
        self.mu = nn.Linear(config.hidden_dim, config.noise_dim)
        self.log_std = nn.Linear(config.hidden_dim, config.noise_dim)
        for head in (self.mu, self.log_std):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def standardise(self, features: Tensor) -> Tensor:
        if features.ndim != 2 or features.shape[1] != self.config.feature_dim:
            raise ValueError(f"the noise actor reads (batch, {self.config.feature_dim}) observation features, got "
                             f"shape {tuple(features.shape)} (was the policy's observation layout changed after it was "
                             f"trained?).")
        return (features.to(self.feature_mean.dtype) - self.feature_mean) / self.feature_scale

    def set_standardisation(self, features: Tensor) -> None:
        """Standardise by these features' mean and spread (N, feature_dim)."""
        self.feature_mean.copy_(features.mean(0))
        self.feature_scale.copy_(features.std(0, unbiased=False).clamp_min(1e-3))

    def _heads(self, features: Tensor) -> tuple[Tensor, Tensor]:
        h = self.body(self.standardise(features))
        return self.mu(h), self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _shaped(self, flat: Tensor) -> Tensor:
        return flat.view(flat.shape[0], self.config.horizon, self.config.action_dim)

    def sample(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """A reparameterised draw and its log-density: (noise (B, horizon, action_dim), log_prob (B,))."""
        mu, log_std = self._heads(features)
        u = mu + log_std.exp() * torch.randn_like(mu)
        w = torch.tanh(u)
        gauss = -0.5 * ((u - mu) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        # change of variables through magnitude * tanh: log|dw/du| = log(magnitude) + log(1 - tanh(u)^2)
        log_prob = (gauss - torch.log1p(-w.pow(2) + 1e-6) - math.log(self.config.magnitude)).sum(-1)
        return self._shaped(self.config.magnitude * w), log_prob

    def mode(self, features: Tensor) -> Tensor:
        """The deterministic noise ``magnitude * tanh(mu(s))``, (B, horizon, action_dim)."""
        return self._shaped(self.config.magnitude * torch.tanh(self._heads(features)[0]))

    def forward(self, features: Tensor) -> Tensor:
        """The noise a new chunk starts from, (B, horizon, action_dim): a draw, or the mode when deterministic."""
        if self.config.deterministic:
            return self.mode(features)
        return self.sample(features)[0]
