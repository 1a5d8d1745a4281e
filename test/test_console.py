"""The stack's console: progress and summary on the terminal, node INFO lines in the log.

One drive in one process (``--one-process``: the log sink and the nodes' loggers share it),
and the Console itself: a warning printed while the progress line is up stays whole.
"""

import io
import sys

from conftest import DEFAULT_MAP
from test_stack import run_while_spinning

from mdp_planner.bringup.console import Console


def test_terminal_has_progress_and_summary_and_the_log_has_the_info_lines(executor, tmp_path):
    cmd = [sys.executable, '-m', 'mdp_planner.bringup', '--one-process', '--map',
           str(DEFAULT_MAP), '--timeout', '120', '--record', str(tmp_path / 'run.json')]
    code, out = run_while_spinning(executor, cmd, 180)
    assert code == 0, out[-3000:]
    log = tmp_path / 'stack.log'
    assert f'node logs: {log}' in out
    assert 'to go' in out and 'ETA' in out and 'route changes' in out
    assert 'plan length [m]' in out and 'success            True' in out
    assert '[INFO]' not in out, out[-3000:]
    text = log.read_text()
    for node in ('map_node', 'planner_node', 'sim_node', 'controller_node'):
        assert '[INFO]' in text and f'[{node}]' in text, node


def test_a_warning_gets_a_line_of_its_own_under_the_progress_line():
    out = io.StringIO()
    console = Console(stream=out)
    console.progress('t=   1.00 s  to go   3.00 m')
    console.line('[WARN] [1.0] [sim_node]: something')
    console.progress('t=   2.00 s  to go   2.50 m')
    console.end_progress()
    lines = [seg.strip() for seg in out.getvalue().replace('\r', '\n').split('\n')]
    assert '[WARN] [1.0] [sim_node]: something' in lines
    assert out.getvalue().endswith('\n')
    assert lines.count('t=   2.00 s  to go   2.50 m') >= 1
