"""Software controller target over UDP: ``stepsight controller``.

Runs the simulated user and the swing controller at 1 kHz against the obstacle estimates received
from ``stepsight stream`` (``SSOB``) and sends the leg state (``SSLG``) back, so the whole loop runs
on one machine over loopback. The loop is being built on ``control.controller`` and ``control.user``;
until they land the command reports that it cannot run.
"""

from __future__ import annotations


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("controller", help="software controller target: simulated user + swing controller at 1 kHz over UDP",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", default="127.0.0.1:5006", help="HOST:PORT to receive SSOB obstacle messages on (default %(default)s)")
    p.add_argument("--to", default="127.0.0.1:5005", help="HOST:PORT to send SSLG leg states to (default %(default)s)")
    p.set_defaults(func=run)


def run(args) -> int:
    from perception.cli import CommandError

    raise CommandError("controller: the software target needs control.controller and control.user, which are not in this build yet")
