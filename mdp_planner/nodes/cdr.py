"""Read a serialized ROS 2 message (CDR, as a ``raw=True`` subscription gets it) into numpy.

rclpy's deserializer makes one Python object per element: a roadmap MarkerArray on
warehouse (87k ``geometry_msgs/Point``) takes ~0.2 s, per subscriber. :func:`read` walks
the same bytes with the message class's own field list (``get_fields_and_field_types``,
so the layout is the installed distro's) and returns a tree of SimpleNamespace objects
with the message's field names, where a sequence or array of numbers -- or of messages
made of one numeric type, such as Point or ColorRGBA -- is one numpy array ((n,) or (n, k)).
test_cdr checks it against rclpy's deserializer on generated messages. Plain CDR (XCDR1),
either byte order; anything else raises CdrError (deserialize the usual way then).
"""

from __future__ import annotations

import importlib
import re
from functools import lru_cache
from types import SimpleNamespace

import numpy as np

#: ROS IDL primitive -> numpy type (byte order added per message)
PRIMITIVES = {
    'boolean': 'u1', 'octet': 'u1', 'byte': 'u1', 'char': 'u1', 'uint8': 'u1', 'int8': 'i1',
    'int16': 'i2', 'uint16': 'u2', 'int32': 'i4', 'uint32': 'u4', 'int64': 'i8',
    'uint64': 'u8', 'float': 'f4', 'double': 'f8',
}
#: encapsulation id (bytes 0-1) -> (byte order, largest alignment): plain CDR (XCDR1), what
#: rmw_fastrtps and rmw_cyclonedds put on the wire for ROS 2 types
ENCAPSULATIONS = {0: ('>', 8), 1: ('<', 8)}
_SEQUENCE = re.compile(r'sequence<([^,>]+)(?:, ?\d+)?>$')
_ARRAY = re.compile(r'(.+)\[(\d+)\]$')
_STRING = re.compile(r'string(?:<=\d+)?$')


class CdrError(ValueError):
    """The bytes are not a serialized message of the given type."""


@lru_cache(maxsize=None)
def _fields(type_name: str):
    """[(field, kind, element, count)] of message type ``pkg/Name``; count None = sequence."""
    package, name = type_name.split('/')
    cls = getattr(importlib.import_module(f'{package}.msg'), name)
    out = []
    for field, spec in cls.get_fields_and_field_types().items():
        count = None
        seq, arr = _SEQUENCE.match(spec), _ARRAY.match(spec)
        if seq:
            spec = seq.group(1)
        elif arr:
            spec, count = arr.group(1), int(arr.group(2))
        else:
            count = 1
        if spec in PRIMITIVES:
            kind = 'number'
        elif _STRING.match(spec):
            kind = 'string'
        elif '/' in spec:
            kind = 'message'
        else:
            raise CdrError(f'{type_name}.{field}: type {spec!r} not supported')
        out.append((field, kind, spec, count))
    return tuple(out)


@lru_cache(maxsize=None)
def _flat_numeric(type_name: str):
    """The numpy type if every field of ``type_name`` is one scalar of one number type."""
    kinds = {(kind, element, count) for _, kind, element, count in _fields(type_name)}
    if len(kinds) == 1:
        kind, element, count = kinds.pop()
        if kind == 'number' and count == 1 and element != 'boolean':
            return PRIMITIVES[element]
    return None


class _Reader:
    def __init__(self, data):
        data = memoryview(data).cast('B')
        if len(data) < 4:
            raise CdrError('shorter than the encapsulation header')
        kind = data[1] | (data[0] << 8)
        if kind not in ENCAPSULATIONS:
            raise CdrError(f'unknown encapsulation {kind:#06x}')
        self.order, self.max_align = ENCAPSULATIONS[kind]
        self.buf = data[4:]
        self.pos = 0

    def align(self, size: int):
        size = min(size, self.max_align)
        self.pos += -self.pos % size

    def take(self, nbytes: int) -> memoryview:
        if nbytes < 0 or self.pos + nbytes > len(self.buf):
            raise CdrError(f'truncated: {nbytes} bytes wanted at {self.pos} of '
                           f'{len(self.buf)}')
        out = self.buf[self.pos:self.pos + nbytes]
        self.pos += nbytes
        return out

    def numbers(self, code: str, count: int) -> np.ndarray:
        size = int(code[1])
        if count:
            self.align(size)
        return np.frombuffer(self.take(size * count), dtype=self.order + code)

    def length(self) -> int:
        return int(self.numbers('u4', 1)[0])

    def string(self) -> str:
        raw = bytes(self.take(self.length()))
        if not raw.endswith(b'\0'):
            raise CdrError('string without its terminating NUL')
        return raw[:-1].decode('utf-8', errors='replace')

    def message(self, type_name: str) -> SimpleNamespace:
        out = SimpleNamespace()
        for field, kind, element, count in _fields(type_name):
            setattr(out, field, self.value(kind, element, count))
        return out

    def value(self, kind, element, count):
        n = self.length() if count is None else count
        if kind == 'number':
            values = self.numbers(PRIMITIVES[element], n)
            if element == 'boolean':
                values = values.astype(bool)
            return values[0].item() if count == 1 else values
        if kind == 'string':
            values = [self.string() for _ in range(n)]
        elif count != 1 and _flat_numeric(element):
            # Contiguous: each element is k numbers of one type, so k * size is a multiple
            # of the alignment. One array instead of n objects.
            width = len(_fields(element))
            return self.numbers(_flat_numeric(element), n * width).reshape(n, width)
        else:
            values = [self.message(element) for _ in range(n)]
        return values[0] if count == 1 else values


def read(data, msg_class) -> SimpleNamespace:
    """The message of class ``msg_class`` serialized in ``data`` (bytes), as numpy leaves.

    Raises CdrError when the bytes do not hold one whole message of that type.
    """
    module = msg_class.__module__.split('.')
    reader = _Reader(data)
    out = reader.message(f'{module[0]}/{msg_class.__name__}')
    if len(reader.buf) - reader.pos > 3:  # only alignment padding may follow
        raise CdrError(f'{len(reader.buf) - reader.pos} bytes left over')
    return out
