"""How every ``densetact`` command runs: LeRobot-style flags parsed into the command's config dataclass,
the command's function called with the whole config, and bad input reported the same way everywhere."""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from typing import Any

import draccus
from draccus.utils import ParsingError

from lerobot_densetact.errors import DenseTactError

EXIT_BAD_INPUT = 2  # as argparse exits on a bad flag
EXIT_INTERRUPTED = 130  # what a shell reports for a command stopped by Ctrl-C
EXIT_TERMINATED = 143  # ... and for one stopped by SIGTERM


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread as Ctrl-C is, so that a command stopped by ``kill``, a scheduler
    (SLURM, Kubernetes) or a closing session keeps what it has written, as on Ctrl-C."""


def run_command(
    name: str,
    config_class: type,
    command: Callable[[Any], Any],
    argv: list[str] | None,
    summary: Callable[[Any], str] | None = None,
    log_level: int = logging.INFO,
) -> int:
    """Parse ``argv`` into ``config_class``, run ``command(cfg)``, print ``summary(result)``, return 0.

    A :class:`DenseTactError` (raised while parsing, in a config's ``__post_init__``, or by the command)
    becomes one line on stderr, ``densetact <name>: error: <what is wrong and how to fix it>``, and exit
    status 2: the message is the help, a traceback would bury it. Ctrl-C is exit status 130 with one line,
    after whatever the command itself said about what it kept; SIGTERM is handled as Ctrl-C, with exit
    status 143 (a job in the background ignores Ctrl-C, but not SIGTERM)."""
    logging.basicConfig(level=log_level, format="%(levelname)s %(message)s")
    terminated = []
    try:
        with _sigterm_as_interrupt(terminated):
            cfg = draccus.parse(config_class=config_class, args=sys.argv[1:] if argv is None else argv)
            result = command(cfg)
    except (DenseTactError, ParsingError) as err:
        print(f"densetact {name}: error: {_reason(err)}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT) from None
    except KeyboardInterrupt:
        if terminated:
            print(f"densetact {name}: terminated (SIGTERM)", file=sys.stderr)
            return EXIT_TERMINATED
        print(f"densetact {name}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    if summary is not None:
        print(summary(result))
    return 0


@contextlib.contextmanager
def _sigterm_as_interrupt(received: list) -> Iterator[None]:
    """While the command runs, SIGTERM raises :class:`Terminated` (noted in ``received``: the command may
    re-raise it as a plain KeyboardInterrupt after its cleanup); afterwards the previous handler is back."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        received.append(signum)
        raise Terminated

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _reason(err: BaseException) -> str:
    """What to tell the user: draccus wraps a config's own ``__post_init__`` error in a generic "Couldn't
    instantiate class ..." ParsingError; the config's message is the one that names the fix."""
    cause = err
    while cause.__cause__ is not None:
        cause = cause.__cause__
        if isinstance(cause, DenseTactError):
            return str(cause)
    return str(err) if cause is err else f"{err} {cause}"
