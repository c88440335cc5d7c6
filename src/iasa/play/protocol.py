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
"""

from __future__ import annotations

from dataclasses import dataclass

from iasa.errors import ConfigError


@dataclass(frozen=True)
class PlannedEpisode:
    """One episode to fly: its condition (solo or assisted) and reset seed."""

    condition: str
    seed: int
    block: int = 0  # position of the episode's block in the session (protocol)


def plain_plan(episodes: int, seed: int, assisted: bool) -> list[PlannedEpisode]:
    """``episodes`` episodes of one condition; episode ``k`` is reset with ``seed + k``."""
    if episodes < 1:
        raise ConfigError(f"episodes: {episodes!r} is not allowed; it must be >= 1")
    condition = "assisted" if assisted else "solo"
    return [PlannedEpisode(condition, seed + k) for k in range(episodes)]


def block_order(seed: int) -> tuple[str, str]:
    """The protocol's block order for a participant's seed (even: solo first)."""
    return ("solo", "assisted") if seed % 2 == 0 else ("assisted", "solo")


def protocol_plan(episodes_per_block: int, seed: int) -> list[PlannedEpisode]:
    """The study protocol: ``N`` solo and ``N`` assisted episodes, blocks ordered by seed."""
    if episodes_per_block < 1:
        raise ConfigError(
            f"protocol: {episodes_per_block!r} is not allowed; give episodes per block >= 1"
        )
    return [
        PlannedEpisode(condition, seed + i, block)
        for block, condition in enumerate(block_order(seed))
        for i in range(episodes_per_block)
    ]
