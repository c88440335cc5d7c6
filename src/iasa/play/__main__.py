"""``python -m iasa.play``: the play commands on their own command line.

The same commands as ``iasa play`` / ``iasa session-summary`` (see
:func:`iasa.play.commands.register`); handy where the main CLI has not been
rebuilt, and used by the X-server test.
"""

from __future__ import annotations

import typer

from iasa.play.commands import register

app = typer.Typer(
    help="Fly the lander yourself, with or without a copilot; summarise recorded sessions.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
register(app)

if __name__ == "__main__":
    app()
