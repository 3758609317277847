"""`SteerConfig`: the steering driver's draccus config (LeRobot CLI conventions).

    lerobot-prefpi-steer --policy.path=outputs/base/checkpoints/last/pretrained_model \
        --env.type=prefpi_widowx --env.obs_type=state --preference.type=height \
        --iterations=3 --rollouts=40 --train.steps=3000 --output_dir=outputs/steer_height

Targets (exactly one): ``--env.type=...`` (any LeRobot env config, e.g. ``prefpi_widowx``),
``--gym.id=...`` (any gymnasium id, with an observation mapping), or ``--robot.type=...`` (a
LeRobot robot through the adapter interface).
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.robots.config import RobotConfig

from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig, read_config
from lerobot_prefpi.policy.guidance import CFGConfig, GuidanceConfig
from lerobot_prefpi.policy.sampler import SamplerConfig
from lerobot_prefpi.steering.preferences import HeightPreference, PreferenceConfig
from lerobot_prefpi.steering.settings import (
    DPOSettings,
    DSRLSettings,
    FDPPSettings,
    RewardModelSettings,
    TrainSettings,
    WeightsSettings,
)

# prefpi: the paper's method. ifbc: iterative filtered behaviour cloning (fine-tune on the preferred
# buffer D+ only, unconditional, deployed without guidance: w = 0). dpo: iterative Diffusion-DPO
# against the previous iteration (steering/dpo.py). dsrl: DSRL's noise actor over the frozen starting policy, trained on
# the reward model's rewards (steering/dsrl.py). fdpp: DPPO fine-tuning on the reward model's rewards with a KL term
# toward pi_0, from extra online rollouts (steering/fdpp.py). The baselines share everything else.
METHODS = ("prefpi", "ifbc", "dpo", "dsrl", "fdpp")
MIXES = ("branch", "episode")
CONDITION_PATHS = ("embedding", "mlp")
# SteerConfig run settings an older version had, with their defaults there (the state gate in the robot's units: a
# hand-set region, replaced by --weights.learned): a resumed run whose state records one of them at that default
# resumes (steering/loop.py); the command line refuses them
REMOVED_RUN_SETTINGS = {"guidance_gate_below": None, "guidance_gate_dim": -1}


@dataclass
class GymTargetConfig:
    """A gymnasium env as rollout target (``--gym.id=FetchPickAndPlace-v4``).

    Attributes:
        id: gymnasium id; ``package`` is imported first so it registers itself.
        kwargs: ``gym.make`` keyword arguments.
        obs_map: raw observation key -> LeRobot gym key (``agent_pos``, ``environment_state``,
            ``pixels``). Goal-dict envs: ``{"observation": "agent_pos", "desired_goal": "environment_state"}``.
            Several keys mapped to the same target are concatenated in the given order.
        success_key: ``info`` key holding per-step success (``is_success`` for Gymnasium-Robotics).
        task: the language task recorded in datasets.
    """

    id: str = ""  # gymnasium id, e.g. FetchPickAndPlace-v4
    package: str | None = None  # module imported first so the id is registered (gymnasium_robotics, ...)
    kwargs: dict = field(default_factory=dict)  # gym.make keyword arguments (JSON)
    # raw key -> agent_pos | environment_state | pixels/<cam> (JSON)
    obs_map: dict[str, str] = field(default_factory=dict)
    success_key: str = "is_success"  # info key of per-step success
    task: str = ""  # language task recorded in datasets; default the env's
    fps: int = 10  # control rate [Hz]

    def __post_init__(self) -> None:
        if not self.id:
            raise ValueError("`gym.id` must name a gymnasium environment id, got ''.")
        allowed = {"agent_pos", "environment_state", "pixels"}
        bad = {k: v for k, v in self.obs_map.items() if v not in allowed and not v.startswith("pixels/")}
        if bad:
            raise ValueError(f"`gym.obs_map` values must be one of {sorted(allowed)} (or pixels/<cam>), got {bad}.")


@dataclass
class DatasetOutputConfig:
    """Where each iteration's rollouts dataset goes.

    Attributes:
        repo_id: Hub dataset repo for the whole run; iteration k is branch ``iter_KKK``.
            Defaults to ``local/<output_dir name>`` (a local id when nothing is pushed).
        push_to_hub: push each iteration's dataset when it is written.
        push_checkpoints: also push each iteration's checkpoint to ``<repo_id>-policy`` (branch ``iter_KKK``).
        private: create the Hub repos private.
        use_videos: store camera frames as videos (LeRobot's default) rather than images.
    """

    repo_id: str | None = None  # Hub dataset repo (iteration k: branch iter_KKK); default local/<output_dir name>
    push_to_hub: bool = False  # push each iteration's dataset when it is written
    push_checkpoints: bool = False  # also push each checkpoint to <repo_id>-policy (branch iter_KKK)
    private: bool | None = None  # create the Hub repos private
    use_videos: bool = True  # camera frames as videos (LeRobot's default) rather than images


@dataclass
class SteerConfig:
    """PrefPI's Algorithm 1 for K iterations of N rollouts from a starting policy."""

    # --policy.path=<checkpoint dir>: prefpi or a plain diffusion/pi0/pi05/smolvla one
    policy: PreTrainedConfig | None = None
    env: EnvConfig | None = None  # a target (exactly one of env, gym, robot): --env.type=prefpi_widowx, ...
    gym: GymTargetConfig | None = None  # a target: any gymnasium id, --gym.id=... --gym.obs_map=...
    robot: RobotConfig | None = None  # a target: a LeRobot robot, --robot.type=prefpi_widowx250, ...
    # Preference source: --preference.type=height|time|direction|throw|metric|success|file|web|terminal
    preference: PreferenceConfig = field(default_factory=HeightPreference)
    # prefpi | ifbc (behaviour cloning of D+) | dpo (iterative Diffusion-DPO) | dsrl (a noise actor, the policy frozen)
    # | fdpp (DPPO on the reward model's rewards)
    method: str = "prefpi"

    # ---- Algorithm 1
    iterations: int = 3  # K: PrefPI iterations (rollout -> rank -> select -> fine-tune)
    rollouts: int = 40  # N: rollouts per iteration
    top_fraction: float = 0.4  # D+_k = this top fraction of the successful rollouts, in (0, 1]
    buffer_size: int = 40  # FIFO capacity of the preferred buffer D+ [episodes]
    uncond_ratio: float = 0.4  # unconditional : conditional episode draws (the paper's 0.4 : 1)
    mix: str = "branch"  # branch: P(uncond) = r/(1+r) | episode: every D_acc episode weighs r, every D+ one 1
    # the unconditional branch trains on D_acc's rollouts from its newest N iterations only (1: the last policy's
    # successful rollouts, the same policy D+'s newest came from, so the branches differ by the ranking alone);
    # null: all of D_acc (the paper's)
    uncond_window: int | None = None
    # the guidance each deployed PrefPI policy samples with: --guidance.type=cfg|apg|cfg_zero_star, .scale, .start,
    # .stop, .schedule
    guidance: GuidanceConfig = field(default_factory=lambda: CFGConfig(scale=5.0))
    # how each deployed PrefPI policy samples its chunks apart from the guidance (policy/sampler.py; diffusion):
    # --sampler.join_hold=N holds each new chunk's first N entries to the previous chunk's plan
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    # where to guide, learned from each iteration's ranked rollouts: --weights.learned=true deploys
    # w(s, d) = 1 + (w - 1) m(s, d) with m fit on D+ against the unconditional branch's data and a null
    # (steering/weights.py)
    weights: WeightsSettings = field(default_factory=WeightsSettings)
    # a Bradley–Terry reward model fit to every iteration's ranking, on what the policy observes; its held-out pairwise
    # accuracy reported each iteration (steering/reward_model.py)
    reward_model: RewardModelSettings = field(default_factory=RewardModelSettings)
    condition_path: str = "embedding"  # embedding | mlp: the condition path when --policy.path is a plain checkpoint
    eval_rollouts: int = 0  # rollouts of the final policy pi_K into iter_K/ (no ranking, no training); 0 = none
    # with eval_rollouts: also roll out the starting policy pi_0 on the final evaluation's env seeds
    # (iter_K/base_rollouts/), so the summary compares pi_K with pi_0 on the same scenes
    eval_base: bool = False
    train: TrainSettings = field(default_factory=TrainSettings)  # the fine-tune per iteration (--train.*)
    dpo: DPOSettings = field(default_factory=DPOSettings)  # --method=dpo only (--dpo.*)
    dsrl: DSRLSettings = field(default_factory=DSRLSettings)  # --method=dsrl only (--dsrl.*)
    fdpp: FDPPSettings = field(default_factory=FDPPSettings)  # --method=fdpp only (--fdpp.*)
    # diffusion: pi_{k+1} may sample this far (normalised units) beyond what any successful rollout reached, per action
    # dimension; null: the starting box
    action_margin: float | None = None

    # ---- Rollouts
    n_envs: int = 4  # episodes rolled out in lockstep (one batched policy call per step)
    max_steps: int | None = None  # per-episode cap [control steps]; default: the target's episode length
    post_success_steps: int = 10  # frames recorded past a rollout's first success (judged there); 0 = stop at it
    # record what people watch of every rollout (the target's render, as a web or terminal ranking does) whatever
    # ranks them, so that lerobot-prefpi-rank can show a scripted run's rollouts later
    record_video: bool = False
    seed: int = 1000  # env seed of iteration k's episode i: seed + 100000 k + i

    # ---- Outputs
    output_dir: Path | None = None  # where iter_KKK/ go; default outputs/steer/<date_time>
    dataset: DatasetOutputConfig = field(default_factory=DatasetOutputConfig)  # --dataset.repo_id, .push_to_hub, ...
    resume: bool = False  # continue the run in output_dir (finished phases are kept, never re-ranked)
    progress: bool = True  # progress bars
    device: str | None = None  # torch device (default: the checkpoint's)

    def __post_init__(self) -> None:
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            cli_overrides = parser.get_cli_overrides("policy") or []
            self.policy = read_config(policy_path, cli_overrides=cli_overrides)
            self.policy.pretrained_path = Path(policy_path)
        if self.output_dir is None:
            self.output_dir = Path("outputs/steer") / dt.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
        self.output_dir = Path(self.output_dir)
        if self.dataset.repo_id is None:
            self.dataset.repo_id = f"local/{self.output_dir.name}"
        self.validate()

    def validate(self) -> None:
        if self.policy is None or self.policy.pretrained_path is None:
            raise ValueError("give the starting policy with --policy.path=<checkpoint dir> (prefpi or a plain "
                             "LeRobot diffusion/pi0/pi05/smolvla checkpoint).")
        targets = [n for n in ("env", "gym", "robot") if getattr(self, n) is not None]
        if len(targets) != 1:
            raise ValueError(
                "give exactly one rollout target (--env.type=..., --gym.id=... or --robot.type=...), "
                f"got {targets or 'none'}."
            )
        if self.method not in METHODS:
            raise ValueError(f"`method` must be one of {METHODS}, got {self.method!r}.")
        if not (0.0 < self.top_fraction <= 1.0):
            raise ValueError(f"`top_fraction` must be in (0, 1], got {self.top_fraction}.")
        for name in ("iterations", "rollouts", "buffer_size", "n_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"`{name}` must be >= 1, got {getattr(self, name)}.")
        if self.eval_rollouts < 0:
            raise ValueError(f"`eval_rollouts` must be >= 0, got {self.eval_rollouts}.")
        if self.eval_base and self.eval_rollouts == 0:
            raise ValueError("`eval_base=true` rolls out pi_0 on the final evaluation's env seeds and needs "
                             "`eval_rollouts` > 0, got 0.")
        if self.uncond_ratio < 0:
            raise ValueError(f"`uncond_ratio` must be >= 0, got {self.uncond_ratio}.")
        if self.uncond_window is not None and (isinstance(self.uncond_window, bool) or self.uncond_window < 1):
            raise ValueError(f"`uncond_window` must be an integer >= 1 (or null = all of D_acc), "
                             f"got {self.uncond_window!r}.")
        if self.mix not in MIXES:
            raise ValueError(f"`mix` must be one of {MIXES}, got {self.mix!r}.")
        if self.action_margin is not None and not (0.0 <= self.action_margin < 10.0):
            raise ValueError(f"`action_margin` must be in [0, 10) normalised action units or null, "
                             f"got {self.action_margin}.")
        if self.weights.learned and self.method != "prefpi":
            raise ValueError(f"`weights.learned` weighs PrefPI's guidance; --method={self.method} deploys its policy "
                             "unguided. Unset it.")
        kind = self.policy.backbone_type if isinstance(self.policy, PrefPIConfig) else self.policy.type
        if self.weights.learned and kind in ("pi0", "pi05", "smolvla"):
            raise ValueError(f"`weights.learned` (learned guidance weights) applies to diffusion policies; "
                             f"--policy.path holds a {kind} policy. Unset it.")
        if self.sampler.join_hold and kind in ("pi0", "pi05", "smolvla"):
            raise ValueError(f"`sampler.join_hold` holds a diffusion policy's chunks together; --policy.path holds a "
                             f"{kind} policy: leave it 0.")
        if self.reward_model.fit and self.rollouts < 2:
            raise ValueError(f"`reward_model.fit` learns from pairs of one iteration's rollouts: `rollouts` must "
                             f"be >= 2, got {self.rollouts}.")
        if self.reward_model.fit and kind in ("pi0", "pi05", "smolvla"):
            raise ValueError(f"`reward_model.fit` reads the observation features of a diffusion policy; "
                             f"--policy.path is a {kind} policy: leave it false.")
        if self.method in ("dsrl", "fdpp"):
            self._check_reward_method(kind)
        if self.train.reference_learned and not self.weights.learned:
            raise ValueError("`train.reference_learned` holds frames by the learned guidance weights; set "
                             "`weights.learned=true` too, or leave it false.")
        if self.post_success_steps < 0:
            raise ValueError(f"`post_success_steps` must be >= 0, got {self.post_success_steps}.")
        if self.condition_path not in CONDITION_PATHS:
            raise ValueError(f"`condition_path` must be one of {CONDITION_PATHS}, got {self.condition_path!r}.")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"`max_steps` must be >= 1, got {self.max_steps}.")
        if self.dataset.push_to_hub and self.dataset.repo_id.startswith("local/"):
            raise ValueError("`dataset.push_to_hub=true` needs `--dataset.repo_id=<user>/<name>`.")

    def _check_reward_method(self, kind: str) -> None:
        """DSRL and FDPP: a diffusion policy with a DDIM sampler, trained on the reward model's rewards."""
        what = {"dsrl": "steers a diffusion policy's initial noise", "fdpp": "fine-tunes a diffusion policy's "
                "denoising chain (DPPO)"}[self.method]
        if kind != "diffusion":
            raise ValueError(f"`method={self.method}` {what}; --policy.path holds a {kind} policy.")
        backbone = self.policy.backbone if isinstance(self.policy, PrefPIConfig) else self.policy
        if backbone.noise_scheduler_type != "DDIM":
            raise ValueError(f"`method={self.method}` needs a DDIM sampler (a noise names one chunk; DPPO's chain "
                             f"steps are DDIM's): the policy's `noise_scheduler_type` must be DDIM, got "
                             f"{backbone.noise_scheduler_type!r}.")
        if backbone.prediction_type != "epsilon":
            raise ValueError(f"`method={self.method}` needs a policy that predicts the noise: `prediction_type` must "
                             f"be epsilon, got {backbone.prediction_type!r}.")
        if not self.reward_model.fit:
            raise ValueError(f"`method={self.method}` learns from the preference reward model's rewards: set "
                             "`reward_model.fit=true`.")
        if self.method == "dsrl" and self.train.reference_weight > 0:
            raise ValueError(f"`train.reference_weight` holds a fine-tune near pi_0; `method=dsrl` trains no policy "
                             f"weights (the policy stays frozen): set it to 0, got {self.train.reference_weight}.")
        if self.method == "fdpp" and self.train.reference_weight > 0:
            raise ValueError(f"`train.reference_weight` holds a fine-tune near pi_0; `method=fdpp` has its own KL term "
                             f"toward pi_0 (`fdpp.kl_weight`): set it to 0, got {self.train.reference_weight}.")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]
