"""ament-style lint: flake8 (line length 99) and pep257 docstrings over the package."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGETS = ['mdp_planner', 'test', 'benchmarks', 'setup.py', 'launch']


def _run(module, *args):
    paths = [t for t in TARGETS if (ROOT / t).exists()]
    return subprocess.run([sys.executable, '-m', module, *args, *paths], cwd=ROOT,
                          capture_output=True, text=True)


def test_flake8():
    result = _run('flake8', '--max-line-length=99')
    assert result.returncode == 0, 'flake8 found problems:\n' + result.stdout + result.stderr


def test_pep257():
    result = _run('pydocstyle')
    assert result.returncode == 0, 'pep257 found problems:\n' + result.stdout + result.stderr
