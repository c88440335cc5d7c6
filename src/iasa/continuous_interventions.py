"""The intervention rules for continuous commands: the gate, and the tolerance rule.

The continuous copilot's action is ``[main, lateral, gate]`` in ``[-1, 1]``, as in
the authors' SAC code: ``gate <= 0`` executes the pilot's ``[main, lateral]``
command, ``gate > 0`` asks to execute the copilot's two engine commands, and is
an *attempt* to intervene. What an attempt costs and whether it happens is
decided by the same method-independent rule as for discrete actions
(:func:`iasa.interventions.settle_attempts`): penalty/adaptive charge every
intervention, the budget lets attempts through while budget is left and
charges those made after it is spent, tolerance charges nothing. Budgets and
lambda live in the same :class:`~iasa.interventions.InterventionRule`.

The tolerance method has no discrete cascade to try here; its continuous rule
(:func:`tolerance_gate`, :func:`tolerance_gate_among`) sets the gate from a critic:
a SAC tolerance copilot judges the pilot's command with its own critic (see
:mod:`iasa.learning.sac_training` and :mod:`iasa.learning.continuous_policy`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from iasa.errors import check_whole
from iasa.interventions import Decision, settle_attempts, tolerance_threshold

COMMAND_SIZE = 2  # [main, lateral]
GATE = 2  # index of the gate in the copilot's action
DEFAULT_TOLERANCE_SAMPLES = 16  # sampled commands the pilot's command is judged against

#: ``critic(observations [B, obs], commands [B, 2]) -> values [B]``: the copilot's
#: value of executing each command in each observed state.
Critic = Callable[[np.ndarray, np.ndarray], np.ndarray]


def decide_gate(
    copilot_actions: np.ndarray,
    pilot_commands: np.ndarray,
    budget_left: np.ndarray | None = None,
    method: str | np.ndarray = "penalty",
) -> Decision:
    """What is executed and what is charged, for ``[N, 3]`` actions and ``[N, 2]`` commands.

    An open gate (``> 0``) is an attempt; where it happens (see
    :func:`~iasa.interventions.settle_attempts`) the copilot's commands are
    executed, elsewhere the pilot's.
    """
    actions = np.asarray(copilot_actions, dtype=np.float32)
    pilot = np.asarray(pilot_commands, dtype=np.float32)
    intervened, charged = settle_attempts(actions[:, GATE] > 0, budget_left, method)
    executed = np.where(intervened[:, None], actions[:, :COMMAND_SIZE], pilot)
    return Decision(executed, intervened, charged)


def tolerance_accepts_pilot(values: np.ndarray, alpha: float | np.ndarray) -> np.ndarray:
    """Whether the pilot's command is acceptable, from critic values ``[N, M]`` of a set
    of candidate commands whose column 0 is the pilot's: ``Q'(pilot) >= (1 - alpha) max Q'``
    with ``Q' = Q - min Q`` over the row (see :func:`~iasa.interventions.tolerance_threshold`)."""
    shifted, threshold = tolerance_threshold(values, alpha)
    return shifted[:, 0] >= threshold


def tolerance_gate(
    critic: Critic,
    observations: np.ndarray,
    pilot_commands: np.ndarray,
    copilot_commands: np.ndarray,
    alpha: float | np.ndarray,
    rng: np.random.Generator,
    num_samples: int = DEFAULT_TOLERANCE_SAMPLES,
) -> np.ndarray:
    """The continuous tolerance rule (after Reddy et al. 2018): the copilot's ``[N, 3]`` action.

    For each state the critic values a set of candidate commands: the pilot's,
    the copilot's, and ``num_samples`` commands drawn uniformly from ``[-1, 1]^2``
    (from ``rng``). With ``Q' = Q - min Q`` over that set, the pilot's command is
    accepted if ``Q'(pilot) >= (1 - alpha) * max Q'`` (gate -1: it is executed);
    otherwise the copilot's command is executed (gate +1, an intervention, free of
    charge). ``alpha = 1`` never intervenes; ``alpha = 0`` intervenes unless the
    pilot's command is the best of the set.
    """
    check_whole("num_samples", num_samples, 0)
    sampled = rng.uniform(-1.0, 1.0, size=(len(observations), num_samples, COMMAND_SIZE))
    return tolerance_gate_among(
        critic, observations, pilot_commands, copilot_commands, sampled.astype(np.float32), alpha
    )


def tolerance_gate_among(
    critic: Critic,
    observations: np.ndarray,
    pilot_commands: np.ndarray,
    copilot_commands: np.ndarray,
    others: np.ndarray,
    alpha: float | np.ndarray,
) -> np.ndarray:
    """:func:`tolerance_gate` with the other candidate commands given: ``others`` is
    ``[N, M, 2]`` (a state's own sample) or ``[M, 2]`` (one set for every state, e.g.
    :func:`command_grid`). The critic is called once, on the ``N * (M + 2)`` pairs
    in state-major order (each state's pilot's, copilot's, then other commands)."""
    observations = np.asarray(observations, dtype=np.float32)
    pilot = np.asarray(pilot_commands, dtype=np.float32)
    copilot = np.asarray(copilot_commands, dtype=np.float32)
    n = len(observations)
    others = np.asarray(others, dtype=np.float32)
    if others.ndim == 2:
        others = np.broadcast_to(others, (n, *others.shape))
    candidates = np.concatenate([pilot[:, None], copilot[:, None], others], axis=1)
    per_candidate = candidates.shape[1]
    values = np.asarray(
        critic(
            np.repeat(observations, per_candidate, axis=0),
            candidates.reshape(n * per_candidate, COMMAND_SIZE),
        ),
        dtype=np.float64,
    ).reshape(n, per_candidate)
    gate = np.where(tolerance_accepts_pilot(values, alpha), -1.0, 1.0).astype(np.float32)
    return np.concatenate([copilot, gate[:, None]], axis=1)


def command_grid(per_axis: int = 4) -> np.ndarray:
    """``per_axis ** 2`` commands ``[M, 2]`` evenly spaced over ``[-1, 1]^2`` (corners
    included): a fixed candidate set, so a greedy tolerance copilot acts deterministically."""
    check_whole("per_axis", per_axis, 2)
    axis = np.linspace(-1.0, 1.0, per_axis, dtype=np.float32)
    main, lateral = np.meshgrid(axis, axis, indexing="ij")
    return np.stack([main.ravel(), lateral.ravel()], axis=1)
