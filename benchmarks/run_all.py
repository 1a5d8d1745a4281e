"""make bench: run every benchmark and regenerate docs/benchmarks.md.

Each benchmark prints its table on stdout (progress bars go to stderr) and writes JSON
under benchmarks/results/. The section of docs/benchmarks.md between its two markers is
rewritten with each command and the table it printed (benchmarks not run keep their
subsection); the README carries only the headline figures. ``--quick`` passes ``--quick``
to every benchmark (a smaller configuration, minutes instead of an hour).
"""

import argparse
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ['prm', 'planner', 'decision', 'sim', 'td3', 'stack', 'cpu', 'soak', 'fuzz']
START, END = '<!-- benchmarks:start -->', '<!-- benchmarks:end -->'


def run(name, quick):
    """Run one benchmark; return (command, stdout, seconds)."""
    cmd = [sys.executable, f'benchmarks/{name}.py'] + (['--quick'] if quick else [])
    t0 = time.monotonic()
    out = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    shown = ' '.join(['python'] + cmd[1:])
    if out.returncode != 0:
        return shown, out.stdout + f'\n(exit status {out.returncode})', time.monotonic() - t0
    return shown, out.stdout, time.monotonic() - t0


def main():
    """Run the benchmarks named on the command line (default: all); update docs/benchmarks.md."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('names', nargs='*', help=f'benchmarks to run (default: {BENCHMARKS})')
    p.add_argument('--quick', action='store_true')
    args = p.parse_args()
    unknown = set(args.names) - set(BENCHMARKS)
    if unknown:
        p.error(f'unknown benchmarks {sorted(unknown)}; choose from {BENCHMARKS}')
    doc = ROOT / 'docs' / 'benchmarks.md'
    text = doc.read_text()
    if START not in text or END not in text:
        p.error(f'docs/benchmarks.md lacks the {START} ... {END} markers')
    head, rest = text.split(START, 1)
    old_body, tail = rest.split(END, 1)
    sections = split_sections(old_body)
    for name in args.names or BENCHMARKS:
        print(f'== benchmarks/{name}.py', flush=True)
        cmd, out, secs = run(name, args.quick)
        print(out, flush=True)
        sections[name] = (f'### {name}\n\n`{cmd}` ({secs:.0f} s on this machine)\n\n'
                          f'```\n{out.strip()}\n```\n')
    # Benchmarks not run this time keep their section as it was.
    order = BENCHMARKS + [n for n in sections if n not in BENCHMARKS]
    body = '\n'.join(sections[n].rstrip('\n') + '\n' for n in order if n in sections)
    doc.write_text(f'{head}{START}\n{body}\n{END}{tail}')
    print('docs/benchmarks.md updated')


def split_sections(body: str) -> dict:
    """``{name: text}`` of the ``### name`` subsections of the benchmark section."""
    sections, name = {}, None
    for line in body.splitlines(keepends=True):
        if line.startswith('### '):
            name = line[4:].strip()
            sections[name] = ''
        if name is not None:
            sections[name] += line
    return sections


if __name__ == '__main__':
    main()
