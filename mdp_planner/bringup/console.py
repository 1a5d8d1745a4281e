"""A console a person can read while ``stack`` runs.

The nodes' stdout logging is switched off (``--disable-stdout-logs``); :class:`LogSink`
reads every node's log from ``rosout`` instead (in one process or many alike), writes each
line to the run's log file, and hands warnings and errors to :class:`Console`, which prints
them on lines of their own above the progress line (redrawn in place), never through it.
"""

from __future__ import annotations

import datetime
import os
import queue
import sys
import threading
from pathlib import Path

from rcl_interfaces.msg import Log
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: rosout's own profile (rcl's rosout default): a late subscriber still gets the start-up lines.
ROSOUT_QOS = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
LEVELS = {Log.DEBUG: 'DEBUG', Log.INFO: 'INFO', Log.WARN: 'WARN', Log.ERROR: 'ERROR',
          Log.FATAL: 'FATAL'}
WIDTH = 79  # [characters] of the progress line


def format_log(msg) -> str:
    """One rcl_interfaces/Log as ROS prints it: ``[LEVEL] [sec.nsec] [node]: text``."""
    level = LEVELS.get(msg.level, str(msg.level))
    return f'[{level}] [{msg.stamp.sec}.{msg.stamp.nanosec:09d}] [{msg.name}]: {msg.msg}'


def default_log_dir(record_path: str = '') -> Path:
    """Where a run's log goes: beside its record, else a new folder under ROS's log root."""
    if record_path:
        return Path(record_path).resolve().parent
    root = Path(os.environ.get('ROS_LOG_DIR') or Path(os.environ.get(
        'ROS_HOME', Path.home() / '.ros')) / 'log')
    stamp = datetime.datetime.now().strftime('%Y-%m-%d-%H-%M-%S')
    return root / f'stack_{stamp}_{os.getpid()}'


class LogSink(Node):
    """Write every ``rosout`` line to ``log_path``; queue warnings and worse for the terminal."""

    def __init__(self, log_path: Path, terminal_level: int = Log.WARN, **kwargs):
        super().__init__('stack_log_sink', enable_rosout=False, **kwargs)
        self.log_path = Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.log_path, 'a', buffering=1)
        self._file_lock = threading.Lock()
        self.terminal_level = terminal_level
        self.for_terminal: queue.Queue = queue.Queue()
        self.create_subscription(Log, '/rosout', self.log_callback, ROSOUT_QOS)

    def log_callback(self, msg):
        line = format_log(msg)
        with self._file_lock:
            if not self._file.closed:
                self._file.write(line + '\n')
        if msg.level >= self.terminal_level:
            self.for_terminal.put(line)

    def destroy_node(self):
        with self._file_lock:
            self._file.close()
        return super().destroy_node()


class Console:
    """The terminal: a progress line redrawn in place and whole lines printed above it."""

    def __init__(self, show_progress: bool = True, stream=None):
        self.show_progress = show_progress
        self.stream = stream or sys.stdout
        self._progress = ''

    def line(self, text: str) -> None:
        """Print ``text`` on a line of its own, then redraw the progress line below it."""
        if self._progress:
            self.stream.write('\r' + ' ' * WIDTH + '\r')
        self.stream.write(text + '\n')
        if self._progress:
            self.stream.write(self._progress)
        self.stream.flush()

    def progress(self, text: str) -> None:
        """Redraw the progress line (nothing when progress is off)."""
        if not self.show_progress:
            return
        self._progress = '\r' + text.ljust(WIDTH)
        self.stream.write(self._progress)
        self.stream.flush()

    def end_progress(self, text: str = '') -> None:
        """Leave the last progress line (``text`` if given) in place and move below it."""
        if self.show_progress and (text or self._progress):
            self.stream.write(('\r' + text.ljust(WIDTH)) if text else self._progress)
            self.stream.write('\n')
            self.stream.flush()
        self._progress = ''

    def drain(self, sink) -> None:
        """Print every line ``sink`` queued since the last call."""
        if sink is None:
            return
        while True:
            try:
                text = sink.for_terminal.get_nowait()
            except queue.Empty:
                return
            self.line(text)
