"""``--guidance_gate_below`` and ``--guidance_near_within``: the guidance's state gate and near zone,
given in the robot's units.

The policy's gate (``guidance.gate_dim`` / ``gate_below``, policy/guidance.py) compares the
normalised ``observation.state`` the model sees. A person knows the robot's units (the WidowX
gripper opening: 1 open, about 0.64 closed on the cube), so the driver takes the threshold in those
and converts it with the policy's own preprocessor (its ``NormalizerProcessorStep``, the stats the
policy was trained with) before every deployment; the saved checkpoints then carry the normalised
threshold and act the same in ``lerobot-eval`` or any other LeRobot pipeline. The near zone's distance
(``guidance.near_within``, e.g. 0.10 m between the WidowX's cube and plate) stays in the robot's units;
the driver writes ``guidance.near_units``, the affine map from the normalised entries back to them.
"""

from __future__ import annotations

import copy
import math

import torch
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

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


def near_units(preprocessor, key: str, size: int, dims: list[int]) -> list[list[float]]:
    """Per entry of ``dims``, ``[scale, offset]`` with ``robot = scale * normalised + offset`` for the
    policy's normalisation of ``key`` (an affine map per entry: MIN_MAX, MEAN_STD or identity)."""
    from lerobot.processor import TransitionKey, create_transition

    if not all(-size <= d < size for d in dims):
        raise ValueError(f"`guidance_near_dims` must index {key} (size {size}), got {dims}.")
    step = normalizer(preprocessor)
    n0, n1 = (step(create_transition(observation={key: torch.full((1, size), v)}))[TransitionKey.OBSERVATION][key][0]
              for v in (0.0, 1.0))
    units = []
    for d in dims:
        slope = float(n1[d] - n0[d])  # normalised units per robot unit
        if not math.isfinite(slope) or abs(slope) < 1e-12:
            raise ValueError(f"{key}[{d}] is not normalised invertibly (its stats span nothing), so "
                             f"`guidance_near_dims` cannot read it; choose other entries.")
        units.append([1.0 / slope, -float(n0[d]) / slope])
    return units


def gated(guidance: GuidanceConfig, policy_config, preprocessor, below: float | None, dim: int,
          near_within: float | None = None, near_dims: list[int] | None = None,
          near_feature: str = OBS_ENV_STATE) -> GuidanceConfig:
    """A copy of ``guidance`` guiding only while ``observation.state[dim]`` < ``below`` (robot units) and,
    with ``near_within``, only while ``near_dims``' two points of ``near_feature`` are at least that far
    apart (robot units); ``guidance`` itself when neither is given."""
    if below is None and near_within is None:
        return guidance
    inputs = policy_config.input_features or {}
    out = copy.deepcopy(guidance)
    if below is not None:
        feature = inputs.get(OBS_STATE)
        if feature is None:
            raise ValueError(f"`guidance_gate_below` reads observation.state, which the policy does not take (its "
                             f"inputs: {sorted(inputs)}).")
        out.gate_dim = dim
        out.gate_below = normalised_state_value(preprocessor, int(feature.shape[0]), dim, below)
    if near_within is not None:
        feature = inputs.get(near_feature)
        if feature is None:
            raise ValueError(f"`guidance_near_within` reads {near_feature} (`guidance_near_feature`), which the policy "
                             f"does not take (its inputs: {sorted(inputs)}).")
        out.near_feature, out.near_dims, out.near_within = near_feature, list(near_dims), float(near_within)
        out.near_units = near_units(preprocessor, near_feature, int(feature.shape[0]), list(near_dims))
    return out
