"""Build tf2_msgs and nav2_msgs from interfaces/ when no ROS 2 distro provides them.

The pip-only set-up gets ROS 2 Jazzy from PyPI wheels, and PyPI has no tf2_msgs or
nav2_msgs. This script generates them with the Jazzy rosidl / ament_cmake wheels
(requirements-interfaces.txt) into the virtual environment, in the wheels' layout: libraries
in <prefix>/lib, Python packages in site-packages, share/<pkg> with the .json type
descriptions. A package is installed whole or not at all: it is built and installed into a
staging folder, imported from there, and only then copied into the prefix (and removed again
if the copy does not import). `make` runs it; it exits 0 once both packages import.

Run as a script: ``python mdp_planner/tools/build_interfaces.py [--prefix P] [--force]``.
"""

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SOURCES = ROOT / 'interfaces'
FIXUPS = SOURCES / 'cmake' / 'wheel_fixups.cmake'
MARKER = 'built_by_mdp_planner.json'  # in share/<pkg>/: this install is ours, not a distro's

# package -> (module, class names) that the project imports
PACKAGES = {
    'tf2_msgs': ('tf2_msgs.msg', ['TFMessage']),
    'nav2_msgs': ('nav2_msgs.action', ['ComputePathToPose', 'NavigateToPose']),
}

# Imports the types, loads their C type support and round-trips one message through the rmw
# serializer (rmw_fastrtps_cpp), so a package that passes is usable from rclpy.
_PROBE = """
import importlib, json, sys
from rclpy.serialization import deserialize_message, serialize_message
module = importlib.import_module(sys.argv[1])
for name in sys.argv[2:]:
    cls = getattr(module, name)
    msgs = [cls.Goal, cls.Result, cls.Feedback] if hasattr(cls, 'Goal') else [cls]
    for msg in msgs:
        msg.__class__.__import_type_support__()
        assert msg.__class__._TYPE_SUPPORT is not None, msg
        assert deserialize_message(serialize_message(msg()), msg) == msg()
print(json.dumps(module.__file__))
"""


class BuildError(RuntimeError):
    """A step of the build failed; the message says which and why."""


def _staged_env(prefix, stage):
    """Return an environment that imports from the staging folder ``stage`` before ``prefix``.

    The interpreter running this script already went through the wheels' bootstrap (which
    re-executes Python with LD_LIBRARY_PATH set), so the child keeps that guard and gets the
    staged lib folder in front of the library path: staged libraries win over installed ones.
    """
    lib_path = [str(_staged(stage, prefix / 'lib')), os.environ.get('LD_LIBRARY_PATH', '')]
    return dict(os.environ, PYTHONPATH=str(_staged(stage, _site_packages(prefix))),
                LD_LIBRARY_PATH=os.pathsep.join(p for p in lib_path if p))


def _site_packages(prefix):
    """Return the site-packages folder of ``prefix`` (the layout of this interpreter)."""
    rel = Path(sysconfig.get_path('purelib')).relative_to(sysconfig.get_path('data'))
    return prefix / rel


def _staged(stage, path):
    """Return where ``path`` (absolute) lies in a DESTDIR staging folder."""
    return stage / path.relative_to(path.anchor)


def probe(package, env=None):
    """Import ``package``'s interfaces in a fresh interpreter; return (ok, file or error)."""
    module, names = PACKAGES[package]
    out = subprocess.run([sys.executable, '-c', _PROBE, module, *names], env=env,
                         capture_output=True, text=True, timeout=120)
    if out.returncode == 0:
        return True, json.loads(out.stdout.strip().splitlines()[-1])
    lines = (out.stderr or out.stdout).strip().splitlines()
    return False, lines[-1] if lines else f'exit status {out.returncode}'


def source_digest(package):
    """Return a digest of everything the build of ``package`` depends on in this repository."""
    digest = hashlib.sha256()
    files = sorted(p for p in (SOURCES / package).rglob('*') if p.is_file()) + [FIXUPS]
    for path in files:
        digest.update(str(path.relative_to(SOURCES)).encode() + b'\0' + path.read_bytes())
    digest.update(sys.version.encode())
    return digest.hexdigest()


def read_marker(prefix, package):
    """Return the marker our last install of ``package`` into ``prefix`` left, or None."""
    path = prefix / 'share' / package / MARKER
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _run(cmd, log, env, cwd=None):
    """Run one build step, its output into ``log``; raise BuildError with the log's tail."""
    with open(log, 'w') as out:
        result = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=cwd)
    if result.returncode != 0:
        tail = Path(log).read_text(errors='replace').strip().splitlines()[-25:]
        raise BuildError(f'`{" ".join(map(str, cmd[:3]))} ...` exited {result.returncode} '
                         f'(full log: {log}):\n    ' + '\n    '.join(tail))


def _check_tools(prefix):
    """Raise BuildError naming whatever the build needs and this machine lacks."""
    missing = [tool for tool in ('cmake', 'make', 'cc', 'c++') if shutil.which(tool) is None]
    if missing:
        raise BuildError(f'{", ".join(missing)} not found on PATH (a C/C++ toolchain and '
                         'CMake are needed)')
    config = prefix / 'share' / 'rosidl_default_generators' / 'cmake'
    if not config.is_dir():
        raise BuildError(f'{config} is missing: install requirements-interfaces.txt first')


def build(package, prefix, build_base, jobs):
    """Generate, compile and stage ``package``; return the staging folder (a DESTDIR)."""
    _check_tools(prefix)
    work = build_base / package
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    stage = work / 'stage'
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}
    env.update(PATH=os.pathsep.join([str(Path(sys.executable).parent), env.get('PATH', '')]),
               CMAKE_PREFIX_PATH=str(prefix), AMENT_PREFIX_PATH=str(prefix))
    _run(['cmake', '-S', str(SOURCES / package), '-B', str(work / 'build'),
          f'-DCMAKE_INSTALL_PREFIX={prefix}', f'-DCMAKE_PREFIX_PATH={prefix}',
          f'-DCMAKE_PROJECT_INCLUDE={FIXUPS}', f'-DPython3_EXECUTABLE={sys.executable}',
          '-DCMAKE_BUILD_TYPE=Release', '-DBUILD_TESTING=OFF'],
         work / 'configure.log', env)
    _run(['cmake', '--build', str(work / 'build'), '-j', str(jobs)], work / 'build.log', env)
    _run(['cmake', '--install', str(work / 'build')], work / 'install.log',
         dict(env, DESTDIR=str(stage)))
    # ament_cmake_python's byte-compile step ignores DESTDIR; compile the staged copy instead.
    _run([sys.executable, '-m', 'compileall', '-q', str(_staged(stage, _site_packages(prefix)))],
         work / 'compile.log', env)
    return stage


def _remove(prefix, files):
    """Delete ``files`` (relative to ``prefix``) and the folders they leave empty."""
    for rel in sorted(files, reverse=True):
        path = prefix / rel
        if path.is_file() or path.is_symlink():
            path.unlink()
        if path.suffix == '.py':
            shutil.rmtree(path.parent / '__pycache__', ignore_errors=True)
        parent = path.parent
        while parent != prefix and parent.is_dir() and not any(parent.iterdir()):
            parent.rmdir()
            parent = parent.parent


def _write_marker(prefix, package, digest, files):
    """Record our install of ``package``: its source digest and the files it put in prefix."""
    path = prefix / 'share' / package / MARKER
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({'package': package, 'digest': digest, 'files': files},
                               indent=1))


def install(package, prefix, stage):
    """Copy a staged package into ``prefix``, replacing our previous install of it.

    The marker lists the files before they are copied and gets the source digest only once
    the copy imports (see ``ensure``), so an interrupted install is rebuilt and cleaned up.
    """
    old = read_marker(prefix, package)
    if old:
        _remove(prefix, old['files'])
    staged_prefix = _staged(stage, prefix)
    sources = sorted(p for p in staged_prefix.rglob('*') if p.is_symlink() or p.is_file())
    files = [str(p.relative_to(staged_prefix)) for p in sources]
    files.append(str(Path('share') / package / MARKER))
    _write_marker(prefix, package, 'incomplete', files)
    for path in sources:
        target = prefix / path.relative_to(staged_prefix)
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.is_symlink() or target.exists():
            target.unlink()
        if path.is_symlink():
            os.symlink(os.readlink(path), target)
        else:
            shutil.copy2(path, target)
    return files


def ensure(package, prefix, build_base, jobs, force=False, check=False):
    """Make ``package`` importable from ``prefix``; return a one-line account of what it did.

    With ``check``, build nothing and raise BuildError if a build would be needed.
    """
    marker = read_marker(prefix, package)
    ok, where = probe(package)
    if ok and marker is None:
        return f'provided by {where}; nothing to build'
    if ok and not force and marker['digest'] == source_digest(package):
        return 'up to date'
    if check:
        raise BuildError('not up to date: ' + (
            'interfaces/ changed since it was built' if ok else f'it does not import ({where})'))
    start = time.monotonic()
    stage = build(package, prefix, build_base, jobs)
    ok, where = probe(package, _staged_env(prefix, stage))
    if not ok:
        raise BuildError(f'the staged build does not import: {where}')
    files = install(package, prefix, stage)
    ok, where = probe(package)
    if not ok:
        _remove(prefix, files)
        raise BuildError(f'the installed package does not import ({where}); removed it again')
    _write_marker(prefix, package, source_digest(package), files)
    return f'built and installed in {time.monotonic() - start:.1f} s'


def main(argv=None):
    """Build every missing package; exit 1 with the reason if one cannot be built."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--prefix', type=Path, default=Path(sys.prefix),
                        help='install prefix: the virtual environment (default: %(default)s)')
    parser.add_argument('--build-base', type=Path, default=ROOT / 'build' / 'interfaces',
                        help='build folder, logs included (default: %(default)s)')
    parser.add_argument('--jobs', type=int, default=os.cpu_count() or 1)
    parser.add_argument('--force', action='store_true', help='rebuild even if up to date')
    parser.add_argument('--check', action='store_true',
                        help='build nothing; exit 1 unless every package is up to date')
    parser.add_argument('--keep-going', action='store_true',
                        help='exit 0 after a failed build (the project then runs without '
                             'TF and the Nav2 actions)')
    args = parser.parse_args(argv)
    prefix = args.prefix.resolve()
    build_base = args.build_base.resolve()
    errors, missing = 0, []
    for package in PACKAGES:
        try:
            done = ensure(package, prefix, build_base, args.jobs, args.force, args.check)
            print(f'interfaces: {package}: {done}', flush=True)
        except (BuildError, OSError, subprocess.SubprocessError) as exc:
            errors += 1
            usable, _ = probe(package)
            if not usable:
                missing.append(package)
            what = 'is' if args.check else 'could not be built:'
            state = 'the installed copy still imports' if usable else 'it is not installed'
            print(f'interfaces: ERROR: {package} {what} {exc}\n    ({state})',
                  file=sys.stderr, flush=True)
    if missing:
        print(f'interfaces: {", ".join(missing)} missing: mdp_planner runs without TF and '
              'the Nav2 actions. Fix the cause above, then run '
              f'`{sys.executable} {Path(__file__).relative_to(ROOT)}`.',
              file=sys.stderr, flush=True)
    return 0 if errors == 0 or args.keep_going else 1


if __name__ == '__main__':
    sys.exit(main())
