"""``--guidance_gate_below``: the guidance's state gate, given in the robot's units.

The policy's gate (``guidance.gate_dim`` / ``gate_below``, policy/guidance.py) compares the
normalised ``observation.state`` the model sees. A person knows the robot's units (the WidowX
gripper opening: 1 open, about 0.64 closed on the cube), so the driver takes the threshold in those
and converts it with the policy's own preprocessor (its ``NormalizerProcessorStep``, the stats the
policy was trained with) before every deployment; the saved checkpoints then carry the normalised
threshold and act the same in ``lerobot-eval`` or any other LeRobot pipeline.
"""

from __future__ import annotations

import copy

import torch
from lerobot.utils.constants import OBS_STATE

from lerobot_prefpi.policy.guidance import GuidanceConfig
from lerobot_prefpi.steering.action_range import normalizer


def normalised_state_value(preprocessor, state_size: int, dim: int, value: float) -> float:
    """``value`` of ``observation.state[dim]`` (the robot's units) in the policy's normalised units."""
    from lerobot.processor import TransitionKey, create_transition

    if not -state_size <= dim < state_size:
        raise ValueError(f"`guidance_gate_dim` must index observation.state (size {state_size}), got {dim}.")
    state = torch.zeros(1, state_size)
    state[0, dim] = float(value)
    out = normalizer(preprocessor)(create_transition(observation={OBS_STATE: state}))
    return float(out[TransitionKey.OBSERVATION][OBS_STATE][0, dim])


def gated(guidance: GuidanceConfig, policy_config, preprocessor, below: float | None, dim: int) -> GuidanceConfig:
    """A copy of ``guidance`` guiding only while ``observation.state[dim]`` < ``below`` (robot units);
    ``guidance`` itself when ``below`` is None."""
    if below is None:
        return guidance
    feature = (policy_config.input_features or {}).get(OBS_STATE)
    if feature is None:
        raise ValueError(f"`guidance_gate_below` reads observation.state, which the policy does not take (its "
                         f"inputs: {sorted(policy_config.input_features or {})}).")
    out = copy.deepcopy(guidance)
    out.gate_dim = dim
    out.gate_below = normalised_state_value(preprocessor, int(feature.shape[0]), dim, below)
    return out
