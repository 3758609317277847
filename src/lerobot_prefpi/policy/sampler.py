"""``SamplerConfig``: how the diffusion backbone samples its action chunks, apart from how the branches combine.

Guidance (``policy/guidance.py``) says how the two branches' predictions combine at a denoising step and
the guidance weights (``policy/guidance_weights.py``) where; the sampler's options act on the chunk being
sampled whatever the guidance is, w = 0 and plain LeRobot sampling included:

- ``join_hold``: with ``select_action``, each new chunk's first ``join_hold`` entries are held to what the
  previous chunk planned for the same time steps (its entries ``n_action_steps ..``), with weights falling
  linearly from 1 (entry 0: the action just executed) to ``1 / join_hold``, in the predicted clean chunk at
  every denoising step: inpainting, as in real-time chunking (Black et al. 2025). Consecutive chunks then
  cannot jump where they meet, whatever guidance does to each. The plan is kept on the policy and cleared
  by ``reset()``.

``--policy.sampler.join_hold=4`` on LeRobot's CLIs, ``--sampler.join_hold=4`` on the steering driver (which
deploys it with PrefPI's policies only; the baselines sample as LeRobot does).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SamplerConfig:
    """Sampler options of the diffusion backbone.

    Attributes:
        join_hold: hold a new action chunk's first this many entries to the previous chunk's plan (module
            docstring); 0 = off (LeRobot's sampling), 1 = the join itself.
    """

    join_hold: int = 0  # hold a new chunk's first join_hold entries to the previous chunk's plan; 0 = off

    def __post_init__(self) -> None:
        hold = self.join_hold
        if isinstance(hold, bool) or not isinstance(hold, int) or hold < 0:
            raise ValueError(f"`sampler.join_hold` must be a number of chunk entries >= 0 (0 = off; 1 = the join "
                             f"itself), got {hold!r}.")


__all__ = ["SamplerConfig"]
