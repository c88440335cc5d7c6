"""Saved copilots as policies: the deterministic SAC actor, and the policy for an environment.

A continuous (SAC) copilot is deployed as SAC is evaluated: deterministically,
``tanh`` of its actor's mean (:func:`~iasa.learning.sac.squashed_gaussian` without
noise), giving ``[main, lateral, gate]`` per environment. A tolerance copilot's
gate is not its actor's: the continuous tolerance rule
(:func:`~iasa.continuous_interventions.tolerance_gate_among`) sets it, judging
the pilot's command with the copilot's own critic (:class:`OpenGateCritic`)
against the actor's command and the fixed :data:`EVALUATION_CANDIDATES`, so the
greedy copilot is deterministic and a row's action does not depend on the batch.
:func:`copilot_policy` is where a saved model meets an environment: a model is
refused by an environment whose actions are of the other kind.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch
from gymnasium import spaces

from iasa.continuous_interventions import COMMAND_SIZE, GATE, command_grid, tolerance_gate_among
from iasa.learning.network import StackedMLP
from iasa.learning.policy import PopulationPolicy
from iasa.learning.sac import squashed_gaussian, state_part

if TYPE_CHECKING:
    from iasa.interventions import InterventionConfig
    from iasa.models import Model


class _Batch(Protocol):
    """What :func:`copilot_policy` reads of an environment batch (a
    :class:`~iasa.copilot_env.CopilotBatch`): the kind of its copilot's action."""

    action_space: spaces.Space


#: The commands a greedy tolerance copilot judges the pilot's against, besides its own:
#: a 4 x 4 grid over ``[-1, 1]^2`` (as many as training samples afresh each step)
EVALUATION_CANDIDATES = command_grid(4)


def action_kind(batch: _Batch) -> str:
    """``continuous`` for a batch whose copilot action is a vector (a Box), else ``discrete``."""
    return "continuous" if isinstance(batch.action_space, spaces.Box) else "discrete"


def member_forward(network: StackedMLP, inputs: np.ndarray) -> torch.Tensor:
    """``network``'s outputs ``[P, R, out]`` (float64) for ``[P, R, in]`` inputs, each row
    as in any batch, to float32 precision.

    A float32 matrix product's last bit is not a function of the row alone here:
    MKL on this machine (an AMD EPYC, AVX2) rounds by the operands' place and
    alignment in memory, by the number of stacked members, and ATen computes small
    products with its own loop (measured: a copilot's actions changed with the
    number of environments per copilot and with the population's size). A
    continuous action, unlike an argmax, carries such a bit into the flight, and
    a tolerance gate flips on it near a tie. Computed in float64, those
    differences (~1e-16) are far below float32's resolution, so the actions and
    values, rounded to float32 by the callers, do not depend on the batch.
    """
    x = torch.from_numpy(np.asarray(inputs, dtype=np.float64))
    last = len(network.layers) - 1
    with torch.no_grad():
        for k, (w, b) in enumerate(network.layers):
            x = torch.baddbmm(b.double(), x, w.double())
            x = torch.relu(x) if k < last else x
    return x


def intervention_alphas(interventions: Sequence[InterventionConfig]) -> np.ndarray | None:
    """Each copilot's alpha where its method is tolerance (NaN for the others), or ``None``
    when none is (:func:`iasa.learning.policy.tolerance_alphas`, from the interventions)."""
    if not any(i.method == "tolerance" for i in interventions):
        return None
    return np.array([i.alpha if i.method == "tolerance" else np.nan for i in interventions])


class OpenGateCritic:
    """A population's critic as the tolerance rule asks for it
    (:data:`~iasa.continuous_interventions.Critic`): the value of *executing* a command,
    ``min(Q1, Q2)(s, [main, lateral, +1])`` (the gate open: the copilot's pessimistic
    value, as SAC's targets and actor use it).

    ``critic`` holds ``2P`` members, member ``i``'s twins in rows ``2i`` and ``2i + 1``
    (:class:`~iasa.learning.sac.PopulationSAC`'s layout); the ``B`` rows it is
    called on are split evenly and in order among the ``P`` members.
    """

    def __init__(self, critic: StackedMLP) -> None:
        self.critic = critic
        self.members = critic.members // 2

    def __call__(self, observations: np.ndarray, commands: np.ndarray) -> np.ndarray:
        rows = len(observations) // self.members
        gate = np.ones((len(observations), 1), dtype=np.float32)
        x = np.concatenate([observations, commands, gate], axis=1, dtype=np.float32)
        x = x.reshape(self.members, 1, rows, -1)
        twins = np.broadcast_to(x, (self.members, 2, rows, x.shape[-1]))
        values = member_forward(self.critic, twins.reshape(2 * self.members, rows, -1))
        values = values.view(self.members, 2, rows)
        return torch.minimum(values[:, 0], values[:, 1]).reshape(-1).float().numpy()


def with_tolerance_gates(
    actions: np.ndarray,
    alpha: np.ndarray,
    critic: OpenGateCritic,
    observations: np.ndarray,
    pilot_commands: np.ndarray,
    others: np.ndarray,
) -> np.ndarray:
    """``[N, 3]`` copilot ``actions`` whose gate, in the rows whose ``alpha`` (``[N]``) is not
    NaN, is the tolerance rule's: the pilot's command judged by ``critic`` against the
    action's command and ``others`` (``[N, M, 2]`` or ``[M, 2]``); other rows unchanged."""
    tolerance = ~np.isnan(alpha)
    if not tolerance.any():
        return actions
    commands = np.ascontiguousarray(actions[:, :COMMAND_SIZE])
    judged = tolerance_gate_among(
        critic, observations, pilot_commands, commands, others, np.where(tolerance, alpha, 0.0)
    )
    gated = np.array(actions, dtype=np.float32)
    gated[tolerance, GATE] = judged[tolerance, GATE]
    return gated


class DeterministicActorPolicy:
    """The deterministic actions ``tanh(mean)`` of every member's SAC actor; with ``alpha``
    (per member, NaN for members of other methods) and ``critic`` (the members' twin
    critics), the tolerance members' gates are the rule's (see the module docstring).

    The ``N`` rows it acts on are split evenly and in order among the members
    (``N / P`` consecutive rows each, as :class:`PopulationPolicy`'s environments).
    A row's action does not depend on how many rows share the batch
    (:func:`member_forward`: in float64, rounded to float32).
    """

    def __init__(
        self,
        actor: StackedMLP,
        critic: StackedMLP | None = None,
        alpha: np.ndarray | None = None,
    ) -> None:
        self.actor = actor
        self.alpha = None if alpha is None else np.asarray(alpha, dtype=np.float64)
        if self.alpha is not None and critic is None:
            raise ValueError("a tolerance copilot's policy needs its critic")
        self.critic = None if critic is None else OpenGateCritic(critic)

    @classmethod
    def from_models(cls, models: Sequence[Model]) -> DeterministicActorPolicy:
        """The policy of saved continuous copilots, one member each, in order."""
        for model in models:
            model.check_actions("continuous")
        actor = StackedMLP.from_states([m.actor_state for m in models])
        alpha = intervention_alphas([model.run.intervention for model in models])
        if alpha is None:
            return cls(actor)
        twins = [state_part(m.state, name) for m in models for name in ("q1", "q2")]
        return cls(actor, StackedMLP.from_states(twins), alpha)

    def actions(self, observations: np.ndarray) -> np.ndarray:
        """``[N, A]`` float32 actions in ``[-1, 1]`` of ``[N, obs]`` observations (the actor's)."""
        members = self.actor.members
        obs = np.asarray(observations, dtype=np.float32)
        head = member_forward(self.actor, obs.reshape(members, len(obs) // members, -1))
        actions = squashed_gaussian(head, None)[0].float()
        return actions.reshape(len(obs), -1).numpy()

    def __call__(self, observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
        return self.gated(self.actions(observations), observations, pilot_actions)

    def gated(
        self, actions: np.ndarray, observations: np.ndarray, pilot_actions: np.ndarray
    ) -> np.ndarray:
        """``[N, A]`` ``actions`` with the tolerance members' gates set by the rule (the
        others' as they are)."""
        if self.alpha is None:
            return actions
        alpha = np.repeat(self.alpha, len(actions) // len(self.alpha))
        return with_tolerance_gates(
            actions, alpha, self.critic, observations, pilot_actions, EVALUATION_CANDIDATES
        )


def copilot_policy(
    models: Sequence[Model], batch: _Batch, envs_per_member: int = 1
) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:  # iasa.rollout.CopilotPolicy
    """The greedy (discrete) or deterministic (continuous) policy of saved copilots of one
    method flying ``batch``; a model whose actions are not the batch's is refused."""
    kind = action_kind(batch)
    for model in models:
        model.check_actions(kind)
    if kind == "continuous":
        return DeterministicActorPolicy.from_models(models)
    return PopulationPolicy.from_models(models, envs_per_member)
