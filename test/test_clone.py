"""A clone on its own tests itself: nothing a test, benchmark or example reads is outside it.

The repository's files are copied into an empty temporary folder (no sibling data folder beside
it) and the data-dependent tests run there against that copy, with an audit hook that
fails on any file opened under the original checkout's parent.
"""

import os
import re
import subprocess
import sys

from conftest import ROOT

# Tests that read the maps and the MovingAI files (every file of both folders); the
# second maze test repeats the first's reads with other searches, so it runs only once.
DATA_TESTS = ['test/test_occupancy.py', 'test/test_movingai.py', 'test/test_segments.py',
              '-k', 'not maze_single_pair']

AUDIT = '''
import sys
OUTSIDE = {outside!r}
INSIDE = ({inside!r}, sys.prefix, sys.base_prefix, sys.exec_prefix)
def hook(event, args):
    if event == 'open' and isinstance(args[0], str):
        path = args[0]
        if path.startswith(OUTSIDE) and not path.startswith(INSIDE):
            raise RuntimeError('read outside the clone: ' + path)
sys.addaudithook(hook)
'''


def repository_files():
    """Tracked and untracked-but-not-ignored files, as a clone (plus work in progress) has."""
    out = subprocess.run(['git', 'ls-files', '--cached', '--others', '--exclude-standard', '-z'],
                         cwd=ROOT, check=True, capture_output=True).stdout
    return [f for f in out.decode().split('\0') if f and (ROOT / f).is_file()]


def test_repository_names_no_path_outside_it():
    # The name is built here so that this file does not itself name the folder it forbids.
    sibling = 'sha' + 'red'
    pattern = re.compile(rf"\.\./{sibling}|parent / '{sibling}'")
    offenders = []
    for name in repository_files():
        if name.endswith(('.py', '.md', '.yaml', '.cfg', '.txt', 'Makefile')):
            text = (ROOT / name).read_text(errors='replace')
            offenders += [f'{name}: {m.group(0)}' for m in pattern.finditer(text)
                          if name != 'test/test_clone.py']
    assert not offenders


def test_readme_example_paths_exist():
    readme = (ROOT / 'README.md').read_text()
    paths = set(re.findall(r'(?<![\w/.])((?:config|test|benchmarks|docs)/[\w./-]+\.\w+)', readme))
    assert paths, 'the README names no repository file'
    missing = sorted(p for p in paths if not (ROOT / p).exists())
    assert not missing


def test_data_tests_pass_in_a_lone_copy(tmp_path):
    clone = tmp_path / 'clone' / 'mdp_planner'
    for name in repository_files():
        target = clone / name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes((ROOT / name).read_bytes())
    assert not (clone.parent / ('sha' + 'red')).exists()
    site = tmp_path / 'site'
    site.mkdir()
    # Runs first in the child (sitecustomize): any file opened beside the original checkout
    # (a sibling data folder, the original tree) other than the clone's own is an error.
    (site / 'sitecustomize.py').write_text(AUDIT.format(outside=str(ROOT.parent) + os.sep,
                                                        inside=str(clone) + os.sep))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(clone), str(site)]))
    probe = 'import mdp_planner; print(mdp_planner.__file__)'
    where = subprocess.run([sys.executable, '-c', probe], cwd=clone, env=env,
                           capture_output=True, text=True, check=True)
    assert where.stdout.startswith(str(clone)), where.stdout
    proc = subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider',
                           *DATA_TESTS], cwd=clone, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert ' passed' in proc.stdout
