"""`PrefPIConditionPromptStep`: the backbone's prompt steps, and at inference both branches' prompts.

The step wraps ``prompt_steps`` — the backbone pipeline's own prompt builder and tokenizer (pi0.5:
``"Task: ..., State: ...;\\nAction: "`` and the PaliGemma tokenizer) — in their place in the
pipeline. It runs them on the sample's own task, giving the standard
``observation.language.tokens`` exactly as a plain LeRobot policy's pipeline does (what training
uses; a ``"[cfg] ..."`` task is the preference branch). Those steps rewrite ``task`` itself
(pi0.5: the full prompt), so the task as given is kept as ``prefpi.task`` (complementary data),
from which ``PrefPIPolicy.forward`` reads each sample's branch.

Guided sampling needs two prompts for every observation: the unconditional one (the task) and
the conditional one (``"[cfg] " + task``). At inference (a transition without an action) the step
also runs the prompt steps on each, so the conditional tokens are exactly what training saw, and
adds, under ``observation.*`` (the keys LeRobot's pipelines keep)::

    observation.language.tokens_uncond, observation.language.attention_mask_uncond   (B, L)
    observation.language.tokens_cond,   observation.language.attention_mask_cond     (B, L)

Training batches are tokenized once (their own prompt only); the prompt steps are serialised
once, inside this step's entry of ``policy_preprocessor.json``.

Order matters: the step stands where the backbone's prompt steps stood, after normalisation
(pi0.5 writes the normalised, discretised state into its prompt). ``make_flow_pre_post_processors``
places it.

Registered (``prefpi_condition_prompt``) on import of the configuration module, so a saved
``policy_preprocessor.json`` loads wherever a ``prefpi`` config can.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import ProcessorStep, ProcessorStepRegistry
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from lerobot_prefpi.policy.condition import add_condition, strip_condition

BRANCHES = ("uncond", "cond")
# Complementary-data key holding `task` as given (the backbone's prompt steps rewrite `task`).
TASK_AS_GIVEN_KEY = "prefpi.task"


def branch_keys(branch: str) -> tuple[str, str]:
    """(tokens key, attention-mask key) of a branch's prompt: ``observation.language.tokens_cond``..."""
    if branch not in BRANCHES:
        raise ValueError(f"branch must be one of {BRANCHES}, got {branch!r}.")
    return f"{OBS_LANGUAGE_TOKENS}_{branch}", f"{OBS_LANGUAGE_ATTENTION_MASK}_{branch}"


def serialize_step(step: ProcessorStep) -> dict[str, Any]:
    """A step as LeRobot's pipeline JSON writes it: registry name (or class path) + config."""
    entry: dict[str, Any] = {}
    registry_name = getattr(type(step), "_registry_name", None)
    if registry_name:
        entry["registry_name"] = registry_name
    else:
        entry["class"] = f"{type(step).__module__}.{type(step).__name__}"
    entry["config"] = step.get_config()
    return entry


def deserialize_step(entry: dict[str, Any]) -> ProcessorStep:
    """Inverse of :func:`serialize_step` (registry first, then the class path)."""
    if "registry_name" in entry:
        try:
            cls = ProcessorStepRegistry.get(entry["registry_name"])
        except KeyError as e:
            raise ImportError(
                f"PrefPIConditionPromptStep: prompt step {entry['registry_name']!r} is not registered; "
                "import the module that defines it (LeRobot's policy processors are imported by `lerobot.policies`)."
            ) from e
    else:
        module, name = entry["class"].rsplit(".", 1)
        cls = getattr(importlib.import_module(module), name)
    return cls(**entry.get("config", {}))


@ProcessorStepRegistry.register(name="prefpi_condition_prompt")
@dataclass
class PrefPIConditionPromptStep(ProcessorStep):
    """Adds both branches' prompt tokens (``..._uncond`` / ``..._cond``) to the observation.

    Attributes:
        condition_token: the preference-branch prefix (``PrefPIConfig.condition_token``).
        prompt_steps: the backbone's prompt steps, as step objects or as serialised entries
            (``{"registry_name": ..., "config": ...}``, how the pipeline JSON stores them).
    """

    condition_token: str
    prompt_steps: list[Any] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.prompt_steps:
            raise ValueError(
                "PrefPIConditionPromptStep needs `prompt_steps` (the backbone's prompt builder and tokenizer)."
            )
        self.prompt_steps = [s if isinstance(s, ProcessorStep) else deserialize_step(s) for s in self.prompt_steps]

    def _prompted(self, transition: EnvTransition, tasks: list[str] | None = None) -> EnvTransition:
        """``transition`` through the prompt steps (with ``tasks`` as its task, when given)."""
        # The prompt steps may edit complementary data in place: each run gets its own copy.
        complementary = dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        if tasks is not None:
            complementary["task"] = tasks
        out: EnvTransition = {**transition, TransitionKey.COMPLEMENTARY_DATA: complementary}
        for step in self.prompt_steps:
            out = step(out)
        return out

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        complementary = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        tasks = complementary.get("task")
        if tasks is None:  # no prompt: the backbone's own prompt step reports it
            return self._prompted(transition)
        tasks = [tasks] if isinstance(tasks, str) else list(tasks)
        out = self._prompted(transition)
        out[TransitionKey.COMPLEMENTARY_DATA] = {**out[TransitionKey.COMPLEMENTARY_DATA], TASK_AS_GIVEN_KEY: tasks}
        if transition.get(TransitionKey.ACTION) is not None:  # a training batch: its own prompt only
            return out
        observation = dict(out[TransitionKey.OBSERVATION])
        prompts = {
            "uncond": [strip_condition(t, self.condition_token) for t in tasks],
            "cond": [add_condition(t, self.condition_token) for t in tasks],
        }
        for branch, branch_tasks in prompts.items():
            sub = self._prompted(transition, branch_tasks)
            tokens_key, mask_key = branch_keys(branch)
            observation[tokens_key] = sub[TransitionKey.OBSERVATION][OBS_LANGUAGE_TOKENS]
            observation[mask_key] = sub[TransitionKey.OBSERVATION][OBS_LANGUAGE_ATTENTION_MASK]
        return {**out, TransitionKey.OBSERVATION: observation}

    def get_config(self) -> dict[str, Any]:
        return {"condition_token": self.condition_token, "prompt_steps": [serialize_step(s) for s in self.prompt_steps]}

    def reset(self) -> None:
        for step in self.prompt_steps:
            step.reset()

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        out = {kind: dict(feats) for kind, feats in features.items()}
        for step in self.prompt_steps:
            out = step.transform_features(out)
        observation = dict(out.get(PipelineFeatureType.OBSERVATION, {}))
        for branch in BRANCHES:
            for src, dst in zip((OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK), branch_keys(branch), strict=True):
                if src in observation:
                    observation[dst] = observation[src]
        return {**out, PipelineFeatureType.OBSERVATION: observation}
