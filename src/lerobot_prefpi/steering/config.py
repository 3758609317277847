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

from lerobot_prefpi.policy.guidance import CFGConfig, GuidanceConfig
from lerobot_prefpi.steering.dpo import DPOSettings
from lerobot_prefpi.steering.preferences import HeightPreference, PreferenceConfig
from lerobot_prefpi.steering.train import TrainSettings

# prefpi: the paper's method. ifbc: iterative filtered behaviour cloning (fine-tune on the preferred
# buffer D+ only, unconditional, deployed without guidance: w = 0). dpo: iterative Diffusion-DPO
# against the previous iteration (steering/dpo.py). The baselines share everything else.
METHODS = ("prefpi", "ifbc", "dpo")
MIXES = ("branch", "episode")
CONDITION_PATHS = ("embedding", "mlp")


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

    id: str = ""
    package: str | None = None
    kwargs: dict = field(default_factory=dict)
    obs_map: dict[str, str] = field(default_factory=dict)
    success_key: str = "is_success"
    task: str = ""
    fps: int = 10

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

    repo_id: str | None = None
    push_to_hub: bool = False
    push_checkpoints: bool = False
    private: bool | None = None
    use_videos: bool = True


@dataclass
class SteerConfig:
    """PrefPI's Algorithm 1 for K iterations of N rollouts from a starting policy."""

    # Starting policy: --policy.path=<checkpoint dir> (prefpi or a plain backbone checkpoint)
    policy: PreTrainedConfig | None = None
    # Target (exactly one)
    env: EnvConfig | None = None
    gym: GymTargetConfig | None = None
    robot: RobotConfig | None = None
    # Preference source
    preference: PreferenceConfig = field(default_factory=HeightPreference)
    method: str = "prefpi"

    # Algorithm 1
    iterations: int = 3  # K
    rollouts: int = 40  # N per iteration
    top_fraction: float = 0.4  # D+_k = the top 40 percent of the successful rollouts
    buffer_size: int = 40  # FIFO capacity of D+
    uncond_ratio: float = 0.4  # episodes drawn uncond : cond = 0.4 : 1
    # How the ratio weighs: "branch" = P(uncond) = ratio / (1 + ratio) whatever the buffer sizes;
    # "episode" = every D_acc episode weighs `ratio`, every D+ episode 1 (P(uncond) grows with D_acc).
    mix: str = "branch"
    # The guidance every deployed PrefPI policy pi_k samples with (--guidance.type=cfg|apg|cfg_zero_star,
    # --guidance.scale=w, --guidance.start/stop/schedule...; policy/guidance.py). The baselines deploy w = 0.
    guidance: GuidanceConfig = field(default_factory=lambda: CFGConfig(scale=5.0))  # type: ignore[assignment]
    # Condition path when the starting policy is a plain LeRobot checkpoint (a prefpi one keeps its own):
    # "embedding" or "mlp" (PrefPIConfig.condition_path).
    condition_path: str = "embedding"
    # After the last iteration, roll out the final policy pi_K this many times (no ranking, no
    # training) into iter_K/ so the summary ends with how the steered policy behaves; 0 = skip.
    eval_rollouts: int = 0
    train: TrainSettings = field(default_factory=TrainSettings)
    dpo: DPOSettings = field(default_factory=DPOSettings)  # --method=dpo only

    # Diffusion policies sample inside the box their training actions spanned (LeRobot's
    # clip_sample_range in normalised units). A number m lets pi_{k+1} go m beyond the furthest any
    # successful rollout so far went, per action dimension (policy.action_bounds); None = the box
    # stays as the starting policy had it.
    action_margin: float | None = None

    # Rollouts
    n_envs: int = 4  # episodes rolled out in lockstep (batched policy calls)
    max_steps: int | None = None  # per-episode cap; default: the env's episode length
    # Frames recorded past a rollout's first success (the release and the retreat, as the demos
    # record them; success and metrics are still judged at the first success). Env configs with a
    # `terminate_on_success` option (prefpi_widowx) get it turned off for this.
    post_success_steps: int = 10
    seed: int = 1000

    # Outputs
    output_dir: Path | None = None
    dataset: DatasetOutputConfig = field(default_factory=DatasetOutputConfig)
    resume: bool = False
    progress: bool = True
    device: str | None = None

    def __post_init__(self) -> None:
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            cli_overrides = parser.get_cli_overrides("policy") or []
            self.policy = PreTrainedConfig.from_pretrained(policy_path, cli_overrides=cli_overrides)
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
                f"give exactly one rollout target (--env.type=..., --gym.id=... or --robot.type=...), got {targets or 'none'}."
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
        if self.uncond_ratio < 0:
            raise ValueError(f"`uncond_ratio` must be >= 0, got {self.uncond_ratio}.")
        if self.mix not in MIXES:
            raise ValueError(f"`mix` must be one of {MIXES}, got {self.mix!r}.")
        if self.action_margin is not None and not (0.0 <= self.action_margin < 10.0):
            raise ValueError(f"`action_margin` must be in [0, 10) normalised action units or null, got {self.action_margin}.")
        if self.post_success_steps < 0:
            raise ValueError(f"`post_success_steps` must be >= 0, got {self.post_success_steps}.")
        if self.condition_path not in CONDITION_PATHS:
            raise ValueError(f"`condition_path` must be one of {CONDITION_PATHS}, got {self.condition_path!r}.")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"`max_steps` must be >= 1, got {self.max_steps}.")
        if self.dataset.push_to_hub and self.dataset.repo_id.startswith("local/"):
            raise ValueError("`dataset.push_to_hub=true` needs `--dataset.repo_id=<user>/<name>`.")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]
