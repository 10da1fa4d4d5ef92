"""How every `densetact` command stops: SIGTERM is handled as Ctrl-C, and the handler does not outlive it."""

import os
import signal
import time
from dataclasses import dataclass

from lerobot_densetact.cli.command import EXIT_TERMINATED, run_command


@dataclass
class _Config:
    seconds: float = 5.0


def test_sigterm_stops_a_command_as_ctrl_c_does_and_the_previous_handler_comes_back(capsys):
    before = signal.getsignal(signal.SIGTERM)
    cleaned_up = []

    def command(cfg):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(cfg.seconds)  # the signal lands here, as it would in a long flow computation
        finally:
            cleaned_up.append(True)
        return "never"

    start = time.monotonic()
    assert run_command("test", _Config, command, ["--seconds=5"], summary=str) == EXIT_TERMINATED
    assert time.monotonic() - start < 4
    assert cleaned_up == [True]
    assert capsys.readouterr().err.strip().splitlines()[-1] == "densetact test: terminated (SIGTERM)"
    assert signal.getsignal(signal.SIGTERM) is before
