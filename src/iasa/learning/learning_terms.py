"""What a sampled batch of transitions is learned with: each one's lambda and reward scale.

One place for every trainer (Double DQN and SAC populations, learning during play):

- a plain copilot learns each transition with the lambda in force now (an
  adaptive copilot's moves; learning time, not collection time);
- a conditioned copilot (``penalty_range``) with the lambda the transition
  observed (its last input, ``log10 lambda``), or, with ``relabel``, with a
  lambda drawn afresh from the range (:class:`Relabel`);
- a conditioned copilot with ``normalise`` learns the reward divided by
  ``1 + lambda``: ``(raw - lambda * charged) / (1 + lambda)``. For one lambda
  this is a positive constant times the reward, so the best policy at every
  lambda is unchanged; what changes is that the values of every level are of
  one size (at lambda 100 a step's penalised reward is as low as -100 and a
  return reaches -10,000; normalised, a step costs at most 1 and landing still
  pays a little), so one network is not fitted mostly to the highest levels.
  It is the convex scalarisation ``(1 - w) raw - w charged`` with
  ``w = lambda / (1 + lambda)`` of multi-objective RL;
- a Double DQN copilot with ``relabel_pilot`` learns each transition as if the
  pilot had proposed another action (:class:`PilotRelabel`).
"""

from __future__ import annotations

import numpy as np
import torch

from iasa.actions import NUM_ACTIONS
from iasa.interventions import CHARGING_METHODS, InterventionConfig
from iasa.lander import observation_size
from iasa.learning.network import penalty_of
from iasa.learning.replay import Batch
from iasa.seeding import member_rng


def learning_penalty(
    batch_obs: torch.Tensor, penalty: np.ndarray, conditioned: np.ndarray
) -> torch.Tensor:
    """The lambda each sampled transition is learned with, broadcastable to ``[P, B]``.

    A conditioned copilot (``conditioned[i]``) learns each transition with the
    lambda it observed then (its last input); the others with their lambda in force now.
    """
    now = torch.from_numpy(penalty.astype(np.float32))[:, None]
    if not conditioned.any():
        return now
    observed = penalty_of(batch_obs)[..., 0]
    if conditioned.all():
        return observed
    return torch.where(torch.from_numpy(conditioned)[:, None], observed, now)


def members_with(interventions: list[InterventionConfig | None], flag: str) -> np.ndarray:
    """Which members' intervention sets ``flag`` (``conditioned``, ``relabel``, ...)."""
    return np.array([bool(i is not None and getattr(i, flag)) for i in interventions])


class Relabel:
    """Hindsight lambda for a conditioned copilot: each sampled transition is learned at a
    lambda drawn log-uniformly from the range, from each member's own stream.

    The reward is ``raw - lambda * charged`` and the dynamics do not depend on
    lambda, so a transition flown at one lambda is as good a sample for any
    other (as goals are relabelled in universal value functions): every
    transition then trains every level, not just the one it was flown at.
    Both ``s`` and ``s'`` get the new ``log10 lambda`` input.
    """

    def __init__(
        self,
        interventions: list[InterventionConfig | None],
        seeds: list[int],
        stream: str = "relabel",
    ) -> None:
        """Relabel the members whose intervention asks for it, each within its range."""
        self.members = members_with(interventions, "relabel")
        chosen = np.flatnonzero(self.members)
        self.rngs = [member_rng(seeds[m], stream) for m in chosen]
        bounds = np.log10([interventions[m].penalty_range for m in chosen])
        self.low, self.high = bounds[:, :1], bounds[:, 1:]
        self.rows = slice(None) if self.members.all() else torch.from_numpy(self.members)

    def __call__(self, sample: Batch) -> Batch:
        size = sample.obs.shape[1]
        draws = np.stack([rng.random(size) for rng in self.rngs])
        feature = torch.from_numpy((self.low + draws * (self.high - self.low)).astype(np.float32))
        obs, next_obs = sample.obs.clone(), sample.next_obs.clone()
        obs[self.rows, :, -1] = feature
        next_obs[self.rows, :, -1] = feature
        return sample._replace(obs=obs, next_obs=next_obs)


class PilotRelabel:
    """Hindsight pilot actions: each sampled transition is learned as if the pilot had
    proposed a uniformly random action (one per transition, from each member's own
    stream), its charge recomputed (penalty and adaptive: charged when the executed action
    differs from it; tolerance charges nothing).

    On the discrete lander the executed action is always the copilot's, so the next
    state does not depend on what the pilot proposed, nor, for a pilot whose action
    depends on the state only (noop, sensor, the optimal pilot, a person's clone), does
    the pilot's next action: a transition is as good a sample for any pilot action. A
    copilot trained with a noop pilot otherwise never sees another one, and the weights
    of the other five inputs stay as they were drawn (their gradient is zero): with any
    other pilot, such as a person, it flies on random inputs. A pilot that repeats its
    last action (laggy, noisy bursts) is not memoryless, so there the relabelled samples
    are approximate. Budget copilots are not relabelled (their input, the budget left,
    depends on which past actions were interventions).
    """

    def __init__(
        self,
        interventions: list[InterventionConfig | None],
        seeds: list[int],
        pads: list[str],
        stream: str = "relabel-pilot",
    ) -> None:
        """Relabel the members whose intervention asks for it; ``pads`` says where each
        member's pilot action is in its observation (after the state)."""
        members = members_with(interventions, "relabel_pilot")
        self.chosen = np.flatnonzero(members)
        self.rngs = [member_rng(seeds[m], stream) for m in self.chosen]
        offsets = np.array([observation_size(pads[m]) for m in self.chosen])
        #: (members, their rows among the chosen, first pilot-action column) per offset
        self.groups = [
            (torch.from_numpy(self.chosen[offsets == o]), np.flatnonzero(offsets == o), int(o))
            for o in np.unique(offsets)
        ]
        charges = np.array([interventions[m].method in CHARGING_METHODS for m in self.chosen])
        self.charged_members = torch.from_numpy(self.chosen[charges])
        self.charged_rows = torch.from_numpy(np.flatnonzero(charges))

    def __call__(self, sample: Batch) -> Batch:
        size = sample.obs.shape[1]
        drawn = torch.from_numpy(
            np.stack([rng.integers(0, NUM_ACTIONS, size) for rng in self.rngs])
        )
        pilot = torch.nn.functional.one_hot(drawn, NUM_ACTIONS).to(sample.obs.dtype)
        obs = sample.obs.clone()
        for members, rows, first in self.groups:
            obs[members, :, first : first + NUM_ACTIONS] = pilot[rows]
        charged = sample.charged.clone()
        executed = sample.actions[self.charged_members]
        charged[self.charged_members] = (executed != drawn[self.charged_rows]).to(charged.dtype)
        return sample._replace(obs=obs, charged=charged)


def normalised(
    sample: Batch, penalty: torch.Tensor, members: torch.Tensor | None = None
) -> tuple[Batch, torch.Tensor]:
    """``sample`` and ``penalty`` with the rewards of ``members`` (a ``[P]`` bool mask;
    ``None``: every member) divided by ``1 + lambda``: raw rewards and lambda both scaled
    by ``1 / (1 + lambda)``."""
    scale = 1.0 / (1.0 + penalty)
    if members is not None:
        scale = torch.where(members[:, None], scale, torch.ones(()))
    return sample._replace(raw_rewards=sample.raw_rewards * scale), penalty * scale


class LearningTerms:
    """Each member's way of learning a sampled batch (see the module docstring); what
    can be is decided once here, not at every update."""

    def __init__(
        self,
        interventions: list[InterventionConfig | None],
        seeds: list[int],
        relabel_stream: str = "relabel",
        pads: list[str] | None = None,
    ) -> None:
        """``pads``: each member's (needed when one relabels its pilot's actions)."""
        self.conditioned = members_with(interventions, "conditioned")
        normalise = members_with(interventions, "normalise")
        self.normalise = normalise.any()
        #: the normalised members' mask, ``None`` when every member is
        self.normalised_members = None if normalise.all() else torch.from_numpy(normalise)
        relabel = members_with(interventions, "relabel").any()
        self.relabel = Relabel(interventions, seeds, relabel_stream) if relabel else None
        self.relabel_pilot = None
        if members_with(interventions, "relabel_pilot").any():
            if pads is None:
                raise ValueError("relabel_pilot needs each member's pad")
            stream = f"{relabel_stream}-pilot"
            self.relabel_pilot = PilotRelabel(interventions, seeds, pads, stream)

    def __call__(self, sample: Batch, penalty_now: np.ndarray) -> tuple[Batch, torch.Tensor]:
        """The batch to learn from and each transition's lambda (``[P, 1]`` or ``[P, B]``)."""
        if self.relabel_pilot is not None:
            sample = self.relabel_pilot(sample)
        if self.relabel is not None:
            sample = self.relabel(sample)
        penalty = learning_penalty(sample.obs, penalty_now, self.conditioned)
        if self.normalise:
            sample, penalty = normalised(sample, penalty, self.normalised_members)
        return sample, penalty
