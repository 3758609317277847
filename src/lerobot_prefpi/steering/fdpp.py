"""``--method=fdpp``: FDPP, a preference reward model and DPPO fine-tuning of the diffusion policy with a KL term
toward the base.

FDPP (Chen et al. 2025, "Fine-tuning Diffusion Policies with Preferences") learns a Bradley–Terry reward from the
preferences (here the driver's reward model, ``steering/reward_model.py``, fit to every iteration's ranking). It
then fine-tunes the diffusion policy by DPPO (Ren et al. 2025, "Diffusion Policy Policy Optimization"; reference
code ``irom-lab/dppo``) on that reward, with a KL term that keeps the policy near the base. In DPPO the denoising
chain is part of the MDP. Each denoising step ``x_k -> x_{k-1}`` is a Gaussian action:

    pi_theta(x_{k-1} | x_k, s) = N(mu_theta(x_k, k, s), sigma^2 I)

Here ``mu_theta`` is the DDIM update (eta = 0) of the policy's own noise prediction, with its ``clip_sample``.
``sigma`` is the exploration std (DPPO's ``min_sampling_denoising_std``). Only the last denoising step's
sample is executed.

Each iteration:

1. **Online rollouts** (``online_rollouts``, the paper's 50 per iteration): pi_k sampled with that stochastic chain,
   every chunk's chain recorded. These rollouts are never ranked. They live in ``iter_k/online_rollouts/`` and are
   counted apart from the labelled ones (``fdpp.json``: episodes and environment steps).
2. **Rewards and advantages**: the reward model's per-frame reward, scaled to unit spread over the online frames
   (only the scale, never the sign) and summed over each executed chunk with the per-step discount. A value head
   ``V(s)`` is fit on the chunks' Monte-Carlo returns, standardised (the report gives the share of the returns'
   variance it explains). GAE runs over the chunk decisions (``gamma ** n``, ``gae_lambda``), and advantages are
   normalised over the batch (DPPO's ``norm_adv``). Every denoising step of a decision shares its advantage,
   discounted by ``denoising_discount ** (steps before the last)`` (DPPO's ``gamma_denoising``).
3. **PPO** over (decision, denoising step) samples: the clipped ratio loss (``clip``: DPPO's small
   ``clip_ploss_coef``) and FDPP's KL to the base (the value head is fit before the epochs, not in them),
   ``KL(N(mu_theta, sigma^2) || N(mu_base, sigma^2)) = |mu_theta - mu_base|^2 / (2 sigma^2)`` (mean over the
   chunk's entries). Its weight is ``kl_weight``, and the base is the starting policy pi_0.

Only the denoiser (UNet and condition embedding) is trained; the observation features are the policy's own, read
once. The deployed pi_{k+1} is a LeRobot checkpoint of the fine-tuned policy, sampled as usual (deterministic DDIM
from N(0, I), unguided).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from lerobot_prefpi.policy.noise_actor import mlp
from lerobot_prefpi.steering.reward_model import chunk_rewards
from lerobot_prefpi.steering.settings import FDPPSettings

logger = logging.getLogger(__name__)

REPORT_FILE = "fdpp.json"
ONLINE_DIR = "online_rollouts"
ONLINE = -2  # the EpisodeRef iteration naming an online rollout of the iteration at hand (-1: the demonstrations)
ONLINE_SEED_OFFSET = 50_000  # iteration k's online rollout i: env seed seed + 100000 k + 50000 + i (labelled: + i)


def ddim_mean(model, sample: Tensor, timesteps: Tensor, eps: Tensor) -> Tensor:
    """The DDIM update (eta = 0) of ``sample`` (B, T, A) at per-sample ``timesteps`` (B,) given the noise prediction
    ``eps`` (B, T, A), with the scheduler's ``clip_sample``; what diffusers' ``DDIMScheduler.step`` gives, batched over
    timesteps and differentiable. Epsilon prediction only."""
    scheduler = model.noise_scheduler
    cfg = scheduler.config
    alphas = scheduler.alphas_cumprod.to(sample.device, sample.dtype)
    prev = timesteps - cfg.num_train_timesteps // model.num_inference_steps  # what set_timesteps gives the scheduler
    a_t = alphas[timesteps].view(-1, 1, 1)
    final = torch.as_tensor(scheduler.final_alpha_cumprod, dtype=sample.dtype, device=sample.device)
    a_prev = torch.where(prev >= 0, alphas[prev.clamp(min=0)], final).view(-1, 1, 1)
    x0 = (sample - (1 - a_t).sqrt() * eps) / a_t.sqrt()
    if cfg.clip_sample:
        x0 = x0.clamp(-cfg.clip_sample_range, cfg.clip_sample_range)
    return a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps


def step_means(policy, features: Tensor, samples: Tensor, timesteps: Tensor) -> Tensor:
    """mu_theta of the unconditional branch: the next chain sample's mean, (B, T, A), from ``samples`` at
    ``timesteps`` given observation ``features`` (B, F)."""
    model = policy.backbone.diffusion
    emb = model.condition_embedding.weight[0]
    cond = model._condition(features, emb.expand(features.shape[0], -1))
    eps = model.unet(samples, timesteps, global_cond=cond)
    return ddim_mean(model, samples, timesteps, eps)


def gaussian_log_prob(x: Tensor, mean: Tensor, std: float) -> Tensor:
    """log N(x; mean, std^2 I) summed over a chunk's entries, (B,)."""
    var = std ** 2
    return (-(x - mean).pow(2) / (2 * var) - 0.5 * torch.log(torch.tensor(2 * torch.pi * var))).flatten(1).sum(1)


@contextlib.contextmanager
def recording_chains(policy, std: float):
    """Within the block, the policy samples every chunk with DPPO's stochastic chain (``x_{k-1} = mu + std z``,
    unconditional branch) and records it: ``recorder.batches`` is one list per rollout batch (a new one at each
    :meth:`ChainRecorder.new_batch`), holding each chunk decision's chain (B, K + 1, T, A) (x_K first)."""
    model = policy.backbone.diffusion
    recorder = ChainRecorder()

    @torch.no_grad()
    def conditional_sample(batch_size, global_cond=None, generator=None, noise=None):
        cond = global_cond.uncond if hasattr(global_cond, "uncond") else global_cond
        shape = (batch_size, model.config.horizon, model.config.action_feature.shape[0])
        x = noise if noise is not None else torch.randn(shape, dtype=cond.dtype, device=cond.device,
                                                        generator=generator)
        model.noise_scheduler.set_timesteps(model.num_inference_steps)
        chain = [x]
        for t in model.noise_scheduler.timesteps:
            timestep = torch.full((batch_size,), int(t), dtype=torch.long, device=x.device)
            eps = model.unet(x, timestep, global_cond=cond)
            x = ddim_mean(model, x, timestep, eps) + std * torch.randn(x.shape, dtype=x.dtype, device=x.device,
                                                                       generator=generator)
            chain.append(x)
        recorder.record(torch.stack(chain, 1).cpu())
        model.last_sample = x
        return x

    model.conditional_sample = conditional_sample  # an instance attribute: the class's method is back after
    try:
        yield recorder
    finally:
        del model.conditional_sample


class ChainRecorder:
    """The chains :func:`recording_chains` sampled, per rollout batch."""

    def __init__(self):
        self.batches: list[list[Tensor]] = []

    def new_batch(self) -> None:
        self.batches.append([])

    def record(self, chain: Tensor) -> None:
        if not self.batches:
            self.new_batch()
        self.batches[-1].append(chain)


@dataclasses.dataclass
class Decisions:
    """Every chunk decision of the online rollouts: D of them, K denoising steps each."""

    features: Tensor  # (D, F) observation features at the chunk's first frame
    chains: Tensor  # (D, K + 1, T, A) the sampled chain, x_K first
    rewards: Tensor  # (D,) the executed chunk's discounted reward
    done: Tensor  # (D,) 1.0 at an episode's last decision
    episode: Tensor  # (D,) which online rollout

    def __len__(self) -> int:
        return int(self.features.shape[0])


def episode_decisions(features: Tensor, rewards: Tensor, chains: Sequence[Tensor], row: int, n: int,
                      discount: float, episode: int) -> Decisions:
    """One online rollout's decisions: frames 0, n, 2n, ... (``features`` (L, F), ``rewards`` (L,)), their chains the
    ``row``-th of the batch's recorded decisions (one (B, K + 1, T, A) per decision)."""
    length = features.shape[0]
    starts = torch.arange(0, length, n)
    if len(chains) < len(starts):
        raise ValueError(f"fdpp: online rollout {episode} has {length} frames ({len(starts)} chunks) but "
                         f"{len(chains)} recorded chains.")
    done = torch.zeros(len(starts))
    done[-1] = 1.0
    return Decisions(features=features[starts], chains=torch.stack([chains[m][row] for m in range(len(starts))]),
                     rewards=chunk_rewards(rewards, n, discount), done=done,
                     episode=torch.full((len(starts),), episode))


def cat_decisions(parts: Sequence[Decisions]) -> Decisions:
    return Decisions(*(torch.cat([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(Decisions)))


class ValueHead(nn.Module):
    """V(s): standardised features (B, F) -> (B,)."""

    def __init__(self, inputs: int, hidden: int, layers: int):
        super().__init__()
        self.net = nn.Sequential(mlp(inputs, hidden, layers), nn.Linear(hidden, 1))

    def forward(self, z: Tensor) -> Tensor:
        return self.net(z).squeeze(-1)


def discounted_returns(rewards: Tensor, done: Tensor, gamma: float) -> Tensor:
    """Monte-Carlo returns over decisions in episode order (``done`` ends each episode), (D,)."""
    out = torch.zeros_like(rewards)
    running = 0.0
    for i in range(len(rewards) - 1, -1, -1):
        running = rewards[i] + gamma * running * (1 - done[i])
        out[i] = running
    return out


def gae(rewards: Tensor, values: Tensor, done: Tensor, gamma: float, lam: float) -> Tensor:
    """Generalised advantage estimates over decisions in episode order, (D,)."""
    adv = torch.zeros_like(rewards)
    running = 0.0
    for i in range(len(rewards) - 1, -1, -1):
        following = 0.0 if done[i] else values[i + 1]
        delta = rewards[i] + gamma * following - values[i]
        running = delta + gamma * lam * (1 - done[i]) * running
        adv[i] = running
    return adv


@dataclasses.dataclass
class PPOBatch:
    """(decision, denoising step) samples: the step's input and output, its old log-probability, its advantage."""

    features: Tensor  # (B, F)
    samples: Tensor  # (B, T, A) x_k
    targets: Tensor  # (B, T, A) x_{k-1}
    timesteps: Tensor  # (B,) the scheduler's timestep of x_k
    old_log_prob: Tensor  # (B,)
    advantages: Tensor  # (B,)


def dppo_loss(policy, base, batch: PPOBatch, settings: FDPPSettings) -> tuple[Tensor, dict[str, float]]:
    """DPPO's clipped policy loss plus FDPP's KL to ``base`` (weight ``kl_weight``); with the ratio's mean, the
    policy-gradient term and the KL term."""
    mean = step_means(policy, batch.features, batch.samples, batch.timesteps)
    log_prob = gaussian_log_prob(batch.targets, mean, settings.exploration_std)
    ratio = (log_prob - batch.old_log_prob).exp()
    clipped = ratio.clamp(1 - settings.clip, 1 + settings.clip)
    pg = -torch.minimum(ratio * batch.advantages, clipped * batch.advantages).mean()
    with torch.no_grad():
        base_mean = step_means(base, batch.features, batch.samples, batch.timesteps)
    kl = ((mean - base_mean).pow(2) / (2 * settings.exploration_std ** 2)).flatten(1).mean(1).mean()
    loss = pg + settings.kl_weight * kl
    return loss, {"ratio": float(ratio.detach().mean()), "pg": float(pg.detach()), "kl": float(kl.detach()),
                  "clipped": float(((ratio.detach() - 1).abs() > settings.clip).float().mean())}


def ppo_samples(policy, decisions: Decisions, advantages: Tensor, settings: FDPPSettings) -> PPOBatch:
    """Every (decision, denoising step) sample, old log-probabilities under the policy as it is now (D * K of them)."""
    model = policy.backbone.diffusion
    model.noise_scheduler.set_timesteps(model.num_inference_steps)
    timesteps = torch.as_tensor([int(t) for t in model.noise_scheduler.timesteps])  # (K,)
    d, k1 = decisions.chains.shape[:2]
    steps = k1 - 1
    weights = settings.denoising_discount ** torch.arange(steps - 1, -1, -1, dtype=advantages.dtype)  # last: 1
    batch = PPOBatch(features=decisions.features.repeat_interleave(steps, 0),
                     samples=decisions.chains[:, :-1].flatten(0, 1), targets=decisions.chains[:, 1:].flatten(0, 1),
                     timesteps=timesteps.repeat(d), old_log_prob=torch.empty(d * steps),
                     advantages=(advantages[:, None] * weights[None]).flatten())
    with torch.no_grad():
        for i in range(0, len(batch.timesteps), 1024):
            s = slice(i, i + 1024)
            mean = step_means(policy, batch.features[s], batch.samples[s], batch.timesteps[s])
            batch.old_log_prob[s] = gaussian_log_prob(batch.targets[s], mean, settings.exploration_std)
    return batch


def fdpp_update(policy, base, decisions: Decisions, settings: FDPPSettings, seed: int,
                progress: bool = False) -> tuple[dict, list[float]]:
    """Fit the value head, compute the advantages and run the PPO epochs on ``policy`` in place; the report and the
    loss per minibatch."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    feats = decisions.features.float()
    mean, scale = feats.mean(0), feats.std(0, unbiased=False).clamp_min(1e-3)
    z = (feats - mean) / scale
    gamma_n = settings.discount ** policy.config.backbone.n_action_steps
    returns = discounted_returns(decisions.rewards, decisions.done, gamma_n)
    value = ValueHead(z.shape[1], settings.value_hidden_dim, 2)
    value_opt = torch.optim.Adam(value.parameters(), lr=settings.value_lr)
    r_mean, r_std = returns.mean(), returns.std(unbiased=False).clamp_min(1e-6)
    targets = (returns - r_mean) / r_std  # V fit in standardised units (the returns run to tens)
    for _ in range(settings.value_steps):  # V fit on the Monte-Carlo returns before the advantages
        i = torch.randint(len(z), (min(256, len(z)),), generator=generator)
        value_loss = (value(z[i]) - targets[i]).pow(2).mean()
        value_opt.zero_grad()
        value_loss.backward()
        value_opt.step()
    with torch.no_grad():
        values = value(z) * r_std + r_mean
        explained = 1.0 - float((returns - values).var() / returns.var().clamp_min(1e-12))
    adv = gae(decisions.rewards, values, decisions.done, gamma_n, settings.gae_lambda)
    adv = (adv - adv.mean()) / adv.std(unbiased=False).clamp_min(1e-6)
    policy.train()
    batch = ppo_samples(policy, decisions, adv, settings)
    params = [p for name, p in policy.backbone.diffusion.named_parameters()
              if name.startswith(("unet.", "condition_embedding.")) and p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=settings.lr, weight_decay=0.0)
    losses, infos = [], []
    first = None
    epochs = range(settings.epochs)
    if progress:
        from tqdm import tqdm

        epochs = tqdm(epochs, desc="fdpp", leave=False)
    for _ in epochs:
        order = torch.randperm(len(batch.timesteps), generator=generator)
        for i in range(0, len(order), settings.batch_size):
            j = order[i:i + settings.batch_size]
            mini = PPOBatch(*(getattr(batch, f.name)[j] for f in dataclasses.fields(PPOBatch)))
            loss, info = dppo_loss(policy, base, mini, settings)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, settings.grad_clip_norm)
            optimizer.step()
            losses.append(float(loss.detach()))
            infos.append(info)
            first = first or info
    policy.eval()
    tail = infos[-max(1, len(infos) // 10):]
    report = {"decisions": len(decisions), "samples": len(batch.timesteps), "minibatches": len(losses),
              "return_mean": round(float(returns.mean()), 4), "value_loss": round(float(value_loss.detach()), 5),
              "value_explained_variance": round(explained, 4),
              "first_ratio": round(first["ratio"], 6), "kl_last": round(sum(t["kl"] for t in tail) / len(tail), 6),
              "clipped_last": round(sum(t["clipped"] for t in tail) / len(tail), 4)}
    return report, losses
