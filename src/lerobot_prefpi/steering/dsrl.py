"""``--method=dsrl``: DSRL's noise-aliased variant (DSRL-NA), trained on the labelled rollouts with the preference
reward model's rewards.

DSRL (Wagenmaker et al. 2025, "Steering Your Diffusion Policy with Latent Space Reinforcement Learning") keeps the
diffusion policy frozen and learns a policy over its initial noise ``w`` (``policy/noise_actor.py``). The executed
chunk is ``a = pi_dp(s, w)``, the frozen policy's deterministic DDIM chain from ``w``, unguided (the unconditional
branch: what the baselines deploy). The noise-aliased variant (the paper's DSRL-NA; in the authors' code
``ajwagen/dsrl``, the ``DSRL`` class of its Stable-Baselines3 fork) trains three networks:

- an **action critic** ``Q^A(s, a)`` over the executed chunk (``n_action_steps`` actions): two heads, TD backups
  ``y = R + discount^n (1 - done) min_i Q^A_target,i(s', pi_dp(s', w'))`` with ``w' ~ pi^W(s')``
  (``critic_backup_combine_type="min"``), and a Polyak-averaged target;
- a **noise critic** ``Q^W(s, w)``, distilled from the action critic, ``Q^W(s, w) ~ min_i Q^A_i(s, pi_dp(s, w))``
  on noise drawn from N(0, I) (and on the actor's noise), ``noise_critic_steps`` steps per step. It lets the
  actor's gradient reach the noise without back-propagating through the denoising chain, and it rates noise the
  data never tried through the chunks the frozen policy decodes from it;
- the **actor** ``pi^W(w | s)``, a tanh-Gaussian (SAC's): ``min_i Q^W_i(s, w) - alpha log pi^W(w | s)`` maximised,
  ``alpha`` tuned to a target entropy (SAC's automatic coefficient).

Followed from the reference: Tanh hidden layers with LayerNorm, two critic heads combined by their minimum, the
discount per chunk ``discount ** n``, SAC's automatic entropy coefficient with target ``-dim(w)``, a bound on the
noise (``magnitude``, its ``action_magnitude``).

Where this differs, and why:

- **Offline, from the labelled rollouts only** (the PrefPI paper's protocol: the same label budget, no extra
  environment interaction). Transitions are every iteration's rollouts so far, cut at the policy's chunk
  boundaries. Their rewards come from the Bradley–Terry reward model (``steering/reward_model.py``) fit to the
  rankings: ``R`` is the chunk's discounted sum of its per-frame rewards, scaled to unit spread over the frames. Only
  the scale changes, never the sign: a shift would reward or punish episode length.
- **Decoding is batched and refreshed.** On a CPU one decoding of 256 chunks costs ~0.7 s (10 DDIM steps of
  the main job's UNet). So the N(0, I) draws the noise critic is distilled on (``pool_noises`` per state) are decoded
  once. The actor's noise at every next state is decoded again every ``target_refresh`` steps, for the backups and as
  more distillation targets. The reference decodes fresh draws at every step.
- The networks are smaller (``hidden_dim`` x ``layers``; the reference's runs use 2048 x 3).
- **Each iteration** retrains both critics from scratch: the reward model is refit on the new labels, so an old
  critic values another reward. The actor warm-starts from the deployed one (pi_k's).

The deployed policy is the starting policy's weights with the actor in its state dict (a LeRobot checkpoint that
``PrefPIPolicy.from_pretrained`` / ``lerobot-eval`` load and run).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from lerobot_prefpi.policy.noise_actor import NoiseActor, NoiseActorConfig, mlp
from lerobot_prefpi.steering.buffers import EpisodeRef
from lerobot_prefpi.steering.reward_model import chunk_rewards, frame_rewards
from lerobot_prefpi.steering.settings import DSRLSettings

logger = logging.getLogger(__name__)

REPORT_FILE = "dsrl.json"


@dataclasses.dataclass
class Transitions:
    """Chunk-level transitions, N of them: what the policy saw, the chunk it executed, and what followed."""

    states: Tensor  # (N, F) observation features at the chunk's first frame
    actions: Tensor  # (N, n * A) the executed chunk, normalised, flattened
    rewards: Tensor  # (N,) the chunk's discounted reward
    next_states: Tensor  # (N, F) features at the next chunk's first frame (the last frame's where done)
    done: Tensor  # (N,) 1.0 for the episode's last chunk

    def __len__(self) -> int:
        return int(self.states.shape[0])

    @staticmethod
    def cat(parts: Sequence[Transitions]) -> Transitions:
        return Transitions(*(torch.cat([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(Transitions)))


def chunk_transitions(features: Tensor, actions: Tensor, rewards: Tensor, n: int, discount: float) -> Transitions:
    """One episode's transitions at the policy's chunk boundaries (frames 0, n, 2n, ...).

    Args:
        features: (L, F) observation features per frame; actions: (L, A) executed actions; rewards: (L,) per frame.
        n: actions executed per chunk; a last chunk shorter than n repeats the episode's last action.
    """
    length = features.shape[0]
    starts = torch.arange(0, length, n)
    steps = (starts[:, None] + torch.arange(n)[None]).clamp(max=length - 1)  # (C, n)
    following = (starts + n).clamp(max=length - 1)
    done = (starts + n >= length).float()
    return Transitions(states=features[starts], actions=actions[steps].flatten(1),
                       rewards=chunk_rewards(rewards, n, discount), next_states=features[following], done=done)


@torch.no_grad()
def decode_noise(policy, features: Tensor, noise: Tensor, batch: int = 512) -> Tensor:
    """The frozen policy's unguided chunks from ``noise`` (B, horizon, A) at observation ``features`` (B, F):
    the deterministic DDIM chain of its unconditional branch, (B, horizon, A) in normalised units.
    The same chunk ``select_action`` samples from that noise with the policy deployed at w = 0."""
    model = policy.backbone.diffusion
    if policy.config.backbone.noise_scheduler_type != "DDIM":
        raise ValueError(f"--method=dsrl needs a deterministic sampler (DDIM) so that a noise names one chunk; the "
                         f"policy samples with {policy.config.backbone.noise_scheduler_type}.")
    device = next(model.parameters()).device
    emb = model.condition_embedding.weight[0]
    out = []
    for i in range(0, features.shape[0], batch):
        obs = features[i:i + batch].to(device)
        cond = model._condition(obs, emb.expand(obs.shape[0], -1))
        sample = noise[i:i + batch].to(device)
        model.noise_scheduler.set_timesteps(model.num_inference_steps)
        for t in model.noise_scheduler.timesteps:
            timestep = torch.full(sample.shape[:1], t, dtype=torch.long, device=device)
            output = model.unet(sample, timestep, global_cond=cond)
            if model.action_bounds is not None:
                output = model.bound(output, sample, t)
            sample = model.noise_scheduler.step(output, t, sample).prev_sample
        out.append(sample.cpu())
    return torch.cat(out)


def executed(policy, chunk: Tensor) -> Tensor:
    """The part of a sampled chunk (B, horizon, A) that ``select_action`` executes, flattened (B, n * A)."""
    start = policy.config.backbone.n_obs_steps - 1
    return chunk[:, start:start + policy.config.backbone.n_action_steps].flatten(1)


class TwinCritic(nn.Module):
    """Two MLP heads over [standardised state, x]: (B, F), (B, X) -> (2, B)."""

    def __init__(self, inputs: int, hidden: int, layers: int):
        super().__init__()
        self.heads = nn.ModuleList(nn.Sequential(mlp(inputs, hidden, layers), nn.Linear(hidden, 1)) for _ in range(2))

    def forward(self, state: Tensor, x: Tensor) -> Tensor:
        z = torch.cat([state, x.flatten(1)], dim=1)
        return torch.stack([h(z).squeeze(-1) for h in self.heads])


def new_actor(policy, feature_dim: int, settings: DSRLSettings) -> NoiseActor:
    """An untrained noise actor for ``policy``'s sampler (its draws close to N(0, I))."""
    backbone = policy.config.backbone
    return NoiseActor(NoiseActorConfig(feature_dim=feature_dim, horizon=backbone.horizon,
                                       action_dim=int(policy.config.output_features["action"].shape[0]),
                                       hidden_dim=settings.hidden_dim, layers=settings.layers,
                                       magnitude=float(settings.magnitude), deterministic=settings.deterministic))


def episode_transitions(policy, features, reward_model, refs: Sequence[EpisodeRef],
                        settings: DSRLSettings) -> tuple[Transitions, float]:
    """Every rollout's chunk transitions, rewards from ``reward_model`` scaled to unit spread over the frames (the
    scale is returned). ``features``: a ``steering/weights.py`` :class:`EpisodeFeatures` of ``policy``."""
    rewards, scale = frame_rewards(reward_model, features, refs)
    n = policy.config.backbone.n_action_steps
    parts = [chunk_transitions(features(ref)[0], features.actions(ref), rewards[ref], n, settings.discount)
             for ref in refs]
    return Transitions.cat(parts), scale


def train_noise_actor(policy, transitions: Transitions, settings: DSRLSettings, seed: int,
                      actor: NoiseActor | None = None, progress: bool = False,
                      reward_of=None) -> tuple[NoiseActor, dict, list[float]]:
    """DSRL-NA (module docstring) on ``transitions``; the actor (warm-started from ``actor``, else new), the report and
    the action critic's loss per step.

    ``reward_of``: optional ``(states (B, F), chunks (B, horizon, A)) -> (B,)`` rewards of decoded chunks. With it, the
    report gives the mean reward of the chunks decoded from the actor's noise and from N(0, I) at the transition states
    (one-step: the reward the actor's choice gets where the rollouts were).
    """
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    states, next_states = transitions.states.float(), transitions.next_states.float()
    n_trans, feature_dim = states.shape
    if actor is not None and actor.config.feature_dim != feature_dim:
        raise ValueError(f"dsrl: the deployed noise actor reads {actor.config.feature_dim} features, the rollouts "
                         f"give {feature_dim}.")
    if actor is None:  # a new actor standardises by these states; a warm-started one keeps its own (its function)
        actor = new_actor(policy, feature_dim, settings)
        actor.set_standardisation(torch.cat([states, next_states]))
    else:
        actor = copy.deepcopy(actor)
    actor.requires_grad_(True).train()
    mean, scale = actor.feature_mean, actor.feature_scale
    z, z_next = (states - mean) / scale, (next_states - mean) / scale
    noise_dim = actor.config.noise_dim
    chunk_dim = transitions.actions.shape[1]

    # the noise critic's distillation set: N(0, I) draws at every state, decoded once
    pool_w = torch.randn(n_trans * settings.pool_noises, actor.config.horizon, actor.config.action_dim,
                         generator=generator)
    pool_s = states.repeat(settings.pool_noises, 1)
    pool_a = executed(policy, decode_noise(policy, pool_s, pool_w))
    pool_z = z.repeat(settings.pool_noises, 1)

    q_action = TwinCritic(feature_dim + chunk_dim, settings.hidden_dim, settings.layers)
    q_target = copy.deepcopy(q_action).requires_grad_(False)
    q_noise = TwinCritic(feature_dim + noise_dim, settings.hidden_dim, settings.layers)
    log_alpha = torch.zeros((), requires_grad=True)
    target_entropy = float(-noise_dim if settings.target_entropy is None else settings.target_entropy)
    opt = {name: torch.optim.Adam(params, lr=settings.lr) for name, params in
           (("q_action", q_action.parameters()), ("q_noise", q_noise.parameters()), ("actor", actor.parameters()),
            ("alpha", [log_alpha]))}
    gamma_n = settings.discount ** policy.config.backbone.n_action_steps
    next_w = next_a = None
    losses, noise_losses, actor_losses = [], [], []
    steps = range(settings.steps)
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc="dsrl", leave=False)
    for step in steps:
        if step % settings.target_refresh == 0:  # the actor's noise at every next state, decoded
            with torch.no_grad():
                next_w = actor.sample(next_states)[0]
            next_a = executed(policy, decode_noise(policy, next_states, next_w))
        i = torch.randint(n_trans, (settings.batch_size,), generator=generator)
        with torch.no_grad():
            backup = q_target(z_next[i], next_a[i]).min(0).values
            y = transitions.rewards[i] + gamma_n * (1 - transitions.done[i]) * backup
        loss = (q_action(z[i], transitions.actions[i]) - y).pow(2).mean()
        _step(opt["q_action"], loss)
        losses.append(float(loss.detach()))
        for _ in range(settings.noise_critic_steps):
            j = torch.randint(len(pool_z) + n_trans, (settings.batch_size,), generator=generator)
            from_pool = j < len(pool_z)
            jp, jn = j[from_pool], j[~from_pool] - len(pool_z)
            zs, ws = torch.cat([pool_z[jp], z_next[jn]]), torch.cat([pool_w[jp], next_w[jn]])
            with torch.no_grad():
                target = q_action(zs, torch.cat([pool_a[jp], next_a[jn]])).min(0).values
            noise_loss = (q_noise(zs, ws) - target).pow(2).mean()
            _step(opt["q_noise"], noise_loss)
        noise_losses.append(float(noise_loss.detach()))
        w, log_prob = actor.sample(states[i])
        alpha = log_alpha.exp().detach()
        actor_loss = (alpha * log_prob - q_noise(z[i], w).min(0).values).mean()
        _step(opt["actor"], actor_loss)
        actor_losses.append(float(actor_loss.detach()))
        alpha_loss = -(log_alpha * (log_prob.detach() + target_entropy)).mean()
        _step(opt["alpha"], alpha_loss)
        with torch.no_grad():
            for p, tp in zip(q_action.parameters(), q_target.parameters(), strict=True):
                tp.mul_(1 - settings.tau).add_(settings.tau * p)
    actor.eval().requires_grad_(False)
    report = {"transitions": n_trans, "steps": settings.steps, "decoded_pool": len(pool_z),
              "action_critic_loss": _tail(losses), "noise_critic_loss": _tail(noise_losses),
              "actor_loss": _tail(actor_losses), "alpha": round(float(log_alpha.exp()), 5),
              "target_entropy": target_entropy}
    with torch.no_grad():
        mode, base_w = actor.mode(states), pool_w[:n_trans]
        q_mode, q_base = q_noise(z, mode).min(0).values.mean(), q_noise(z, base_w).min(0).values.mean()
        report["noise_critic_actor_minus_base"] = round(float(q_mode - q_base), 4)
        if reward_of is not None:
            report["reward_actor"] = round(float(reward_of(states, decode_noise(policy, states, mode)).mean()), 4)
            report["reward_base"] = round(float(reward_of(states, decode_noise(policy, states, base_w)).mean()), 4)
    return actor, report, losses


def _step(optimizer: torch.optim.Optimizer, loss: Tensor) -> None:
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()


def _tail(values: list[float]) -> float:
    tail = values[-max(1, len(values) // 10):]
    return round(sum(tail) / len(tail), 5)


def chunk_reward(reward_model, scale: float = 1.0):
    """``(states (B, F), chunks (B, horizon, A)) -> (B,)``: the reward model's per-step reward of a decoded chunk at a
    state (its input is the state's features and the chunk averaged over its time, as the model was fit), / scale."""
    def reward_of(states: Tensor, chunks: Tensor) -> Tensor:
        with torch.no_grad():
            return reward_model(torch.cat([states, chunks.mean(1)], dim=1).float()) / scale
    return reward_of
