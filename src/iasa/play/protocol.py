"""Which episodes a session flies: a plain run, or the solo/assisted study protocol.

The protocol follows the human study of Reddy, Dragan & Levine (2018): each
participant flies a block of ``N`` episodes alone and a block of ``N``
episodes with the copilot, and the order of the two blocks alternates
between participants so that practice does not favour one condition. Our
exact reading:

- ``--protocol N`` flies ``2 N`` episodes in two blocks of ``N``;
- the session seed picks the order: an even seed flies the solo block first
  (solo practice, then assisted), an odd seed the assisted block first, so
  participants numbered by seed 0, 1, 2, ... alternate;
- both blocks fly the same ``N`` episodes: position ``i`` of either block is
  reset with seed ``seed + i``, so the two conditions face the same terrains
  and initial pushes;
- every episode is recorded; an episode abandoned with the restart key is
  flown again with the same seed (both attempts are recorded).

With learning during play (``--protocol N --learn``) the assisted block is
Reddy et al.'s fine-tuning design: ``N`` episodes in which the copilot
learns, then ``N`` evaluation episodes with learning frozen. The session
flies ``3 N`` episodes in three blocks: an even seed flies solo, learning,
frozen; an odd seed learning, frozen, solo (learning always precedes its
evaluation). The solo and frozen blocks fly the same episodes (seeds
``seed + i``); the learning block flies others (``seed + N + i``), so the
copilot is evaluated on episodes it did not learn from.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from iasa.errors import ConfigError


@dataclass(frozen=True)
class PlannedEpisode:
    """One episode to fly: its condition (solo or assisted) and reset seed."""

    condition: str
    seed: int
    block: int = 0  # position of the episode's block in the session (protocol)
    learning: bool = False  # an assisted episode in which the copilot learns (--learn)


def plain_plan(
    episodes: int, seed: int, assisted: bool, learning: bool = False
) -> list[PlannedEpisode]:
    """``episodes`` episodes of one condition; episode ``k`` is reset with ``seed + k``
    (``learning``: the copilot learns in every one)."""
    if episodes < 1:
        raise ConfigError(f"episodes: {episodes!r} is not allowed; it must be >= 1")
    condition = "assisted" if assisted else "solo"
    learning = learning and assisted
    return [PlannedEpisode(condition, seed + k, learning=learning) for k in range(episodes)]


def block_order(seed: int) -> tuple[str, str]:
    """The protocol's block order for a participant's seed (even: solo first)."""
    return ("solo", "assisted") if seed % 2 == 0 else ("assisted", "solo")


def protocol_plan(
    episodes_per_block: int, seed: int, learning: bool = False
) -> list[PlannedEpisode]:
    """The study protocol: ``N`` solo and ``N`` assisted episodes, blocks ordered by seed;
    with ``learning``, ``N`` learning episodes before the ``N`` frozen assisted ones."""
    if (
        isinstance(episodes_per_block, bool)
        or not isinstance(episodes_per_block, int)
        or (episodes_per_block < 1)
    ):
        raise ConfigError(
            f"protocol: {episodes_per_block!r} is not allowed; give episodes per block >= 1"
        )
    if learning:
        return learning_protocol_plan(episodes_per_block, seed)
    return [
        PlannedEpisode(condition, seed + i, block)
        for block, condition in enumerate(block_order(seed))
        for i in range(episodes_per_block)
    ]


def learning_protocol_plan(episodes_per_block: int, seed: int) -> list[PlannedEpisode]:
    """Solo, learning and frozen blocks of ``N`` (see the module docstring)."""
    n = episodes_per_block
    solo = [PlannedEpisode("solo", seed + i) for i in range(n)]
    learning = [PlannedEpisode("assisted", seed + n + i, learning=True) for i in range(n)]
    frozen = [PlannedEpisode("assisted", seed + i) for i in range(n)]
    blocks = [solo, learning, frozen] if seed % 2 == 0 else [learning, frozen, solo]
    return [replace(p, block=b) for b, block in enumerate(blocks) for p in block]
