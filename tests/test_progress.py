"""Progress bars: tqdm's redrawn line on a terminal, whole plain lines in a log."""

from __future__ import annotations

import io

from dronecast.progress import progress_bar
from helpers import run_cli


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_gets_whole_lines_and_the_final_state():
    log = io.StringIO()
    bar = progress_bar(range(1000), desc="epoch 1/3", file=log)
    for i in bar:
        bar.set_postfix(loss=i)  # a forced refresh each step: still not a line each step
    text = log.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert 2 <= len(lines) <= 3 and lines[0].startswith("epoch 1/3:   0%")
    assert "1000/1000" in lines[-1] and "loss=999" in lines[-1]


def test_a_terminal_gets_tqdm_redraws():
    screen = _Terminal()
    for _ in progress_bar(range(3), desc="x", file=screen, mininterval=0):
        pass
    assert "\r" in screen.getvalue() and "3/3" in screen.getvalue()


def test_a_command_logging_to_a_file_writes_no_carriage_returns(tmp_path):
    out = run_cli("synth", tmp_path / "root", "--recordings", "3", "--seconds", "2", "--annotations-only")
    assert out.returncode == 0, out.stderr
    assert "synthetic recordings" in out.stderr and "\r" not in out.stderr


def test_a_log_keeps_the_final_state_of_a_transient_bar():
    log = io.StringIO()
    for _ in progress_bar(range(50), desc="fit", file=log, leave=False):
        pass
    assert "50/50" in log.getvalue().splitlines()[-1]
