"""Fly it yourself: keyboard (or gamepad) play with a live copilot, recorded sessions.

- :mod:`iasa.play.keyboard`: keys and gamepad -> the six actions (:class:`HumanPilot`)
  or the continuous lander's ``[main, lateral]`` commands (:class:`HumanCommandPilot`).
- :mod:`iasa.play.app`: the game loop (:class:`PlayApp`), copilots built exactly as
  in training and evaluation (Double DQN on the discrete lander, SAC on the continuous one).
- :mod:`iasa.play.hud`: the heads-up display drawn over Gymnasium's rendering.
- :mod:`iasa.play.session`: crash-safe recording and :func:`load_session`.
- :mod:`iasa.play.protocol`: the solo/assisted study protocol.
- :mod:`iasa.play.commands`: the ``play`` and ``session-summary`` commands.
"""

from __future__ import annotations

import os

# pygame prints a banner on import; the CLI's output is ours.
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
