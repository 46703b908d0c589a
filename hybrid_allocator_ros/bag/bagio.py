"""
Read and write rosbag2 bags (sqlite3 and mcap) with rosbags and the Jazzy typestore.

Everything here streams: bags are read message by message through ``Reader.messages()`` and
written through ``Writer.write()``, so memory does not grow with bag length.

Bags are written in metadata version 8, the version Jazzy's rosbag2 (0.26) writes itself, with
the offered QoS profiles of every topic, so ``ros2 bag info`` and ``ros2 bag play`` on Jazzy
accept them. (Version 9 is Kilted's; Jazzy's reader does not know its QoS layout.)

Bags are written atomically (``AtomicBagWriter``): into a hidden ``.NAME.partial-*`` directory
beside the output, renamed into place on success. mcap files get real CRCs (rosbags writes 0).
"""

import fcntl
import os
from pathlib import Path
import shutil
import sqlite3
import struct
import tempfile
import zlib

from rosbags.interfaces import (
    Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime)
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import get_typestore, Stores

from ..node.messages import unpack_wrench_cdr

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

WRENCH = 'geometry_msgs/msg/Wrench'
FLOAT64_ARRAY = 'std_msgs/msg/Float64MultiArray'
INT16_ARRAY = 'std_msgs/msg/Int16MultiArray'

METADATA_VERSION = 8
STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
#: The longest file name suffix inside the bag directory (NAME/NAME.SUFFIX): rosbags names the
#: storage file after the directory, and sqlite keeps its rollback journal beside the .db3.
STORAGE_SUFFIX = {'mcap': '.mcap', 'sqlite3': '.db3-journal'}
#: SQLite's unix VFS refuses longer paths (MAX_PATHNAME in os_unix.c): "unable to open".
SQLITE_MAX_PATHNAME = 512


class BagError(Exception):
    """A bag that cannot be used: missing, corrupt, or without the expected topics and types."""


def qos(reliable=True, transient_local=False, depth=10):
    """Return a rosbags QoS profile (what a publisher of the topic offers)."""
    zero = QosTime(0, 0)
    return Qos(
        history=QosHistory.KEEP_LAST, depth=depth,
        reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        durability=(QosDurability.TRANSIENT_LOCAL if transient_local
                    else QosDurability.VOLATILE),
        deadline=zero, lifespan=zero, liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=zero, avoid_ros_namespace_conventions=False)


# What the node's publishers offer: latched (reliable + transient local) for fault state.
QOS_STREAM = qos()
QOS_LATCHED = qos(transient_local=True, depth=1)


def open_reader(path):
    """
    Open a rosbag2 bag (directory, or a bare .mcap / .db3 file) for streaming.

    Returns an open ``rosbags.rosbag2.Reader``; raises BagError with a message naming the path
    for a missing, unreadable or corrupt bag.
    """
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such bag')
    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, OSError, ValueError, KeyError, TypeError) as exc:
        raise BagError(f'{path}: not a readable rosbag2 bag ({exc})') from exc
    except Exception as exc:  # noqa: B902 - rosbags raises assorted errors on damaged files
        raise BagError(f'{path}: not a readable rosbag2 bag ({type(exc).__name__}: {exc})') \
            from exc
    return reader


def topic_types(reader):
    """Return {topic: msgtype} of an open reader (msgtype None if a topic has several)."""
    return {name: info.msgtype for name, info in reader.topics.items()}


def connections_for(reader, topic):
    """Return the reader's connections on ``topic`` (empty list if none)."""
    return [c for c in reader.connections if c.topic == topic]


def stream(reader, connections):
    """Yield (connection, timestamp_ns, rawdata) in log-time order; corrupt storage -> BagError."""
    try:
        yield from reader.messages(connections=connections)
    except (ReaderError, OSError, ValueError, KeyError, TypeError, EOFError) as exc:
        raise BagError(f'{reader.path}: damaged bag while reading messages ({exc})') from exc
    except Exception as exc:  # noqa: B902 - sqlite3/mcap/zstd raise their own error types
        raise BagError(f'{reader.path}: damaged bag while reading messages '
                       f'({type(exc).__name__}: {exc})') from exc


def deserialize(raw, msgtype, where=''):
    """Deserialize CDR bytes; a message that does not decode as ``msgtype`` -> BagError."""
    try:
        return TYPESTORE.deserialize_cdr(raw, msgtype)
    except Exception as exc:  # noqa: B902 - the CDR decoder raises struct/index/assertion errors
        raise BagError(f'{where}: message does not decode as {msgtype} ({exc})') from exc


def decode_wrench(raw, where=''):
    """Return a Wrench's fields from its CDR bytes; one that does not decode -> BagError.

    A little-endian plain CDR wrench (what rosbag2 records) is unpacked directly
    (``node.messages.unpack_wrench_cdr``, a WrenchFields), anything else (big-endian, another
    encapsulation, a damaged message) goes through :func:`deserialize`. ``where`` may be a
    callable returning the place named in an error (built only then).
    """
    fields = unpack_wrench_cdr(raw)
    if fields is not None:
        return fields
    return deserialize(raw, WRENCH, where() if callable(where) else where)


def serialize(msg, msgtype):
    """Serialize a rosbags message object to CDR bytes (what DDS puts on the wire)."""
    return bytes(TYPESTORE.serialize_cdr(msg, msgtype))


def make_wrench(tau_x, tau_y, tau_n):
    """Return a rosbags Wrench: force.x = tau_X, force.y = tau_Y, torque.z = tau_N."""
    vector3 = TYPESTORE.types['geometry_msgs/msg/Vector3']
    wrench = TYPESTORE.types[WRENCH]
    return wrench(force=vector3(x=float(tau_x), y=float(tau_y), z=0.0),
                  torque=vector3(x=0.0, y=0.0, z=float(tau_n)))


def wrench_tau(msg):
    """Return (tau_X, tau_Y, tau_N) of a Wrench (rosbags or rclpy message)."""
    return (msg.force.x, msg.force.y, msg.torque.z)


def wrench_fields(msg):
    """Return all six components of a Wrench (the node rejects a non-finite one anywhere)."""
    f, t = msg.force, msg.torque
    return (f.x, f.y, f.z, t.x, t.y, t.z)


def make_array(msgtype, values):
    """Return a rosbags Float64MultiArray / Int16MultiArray holding ``values`` (no layout)."""
    import numpy as np
    layout = TYPESTORE.types['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0)
    dtype = np.float64 if msgtype == FLOAT64_ARRAY else np.int16
    return TYPESTORE.types[msgtype](layout=layout, data=np.asarray(values, dtype=dtype))


PARTIAL_TAG = '.partial-'
#: A file inside every partial directory, flock'ed by the writer while it is alive.
PARTIAL_LOCK = '.writer.lock'


def _os_reason(exc):
    """Return the human reason of an OS / sqlite / rosbags error (no traceback)."""
    if isinstance(exc, OSError) and exc.errno is not None:
        return os.strerror(exc.errno)
    return str(exc) or type(exc).__name__


def sweep_partials(parent):
    """Remove ``.*.partial-*`` directories in ``parent`` whose writer is gone; return them.

    A writer holds an flock on ``PARTIAL_LOCK`` inside its partial directory for as long as it
    lives (``lock_free``). A partial directory whose lock can be taken therefore belongs to no
    live writer: it is what a killed run left, and the next AtomicBagWriter in the same
    directory removes it. Directories without a lock file are left alone (they may be another
    writer's, being created).
    """
    removed = []
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return removed
    for entry in entries:
        if not (entry.name.startswith('.') and PARTIAL_TAG in entry.name and entry.is_dir()):
            continue
        if lock_free(os.path.join(entry.path, PARTIAL_LOCK)):
            shutil.rmtree(entry.path, ignore_errors=True)
            removed.append(Path(entry.path))
    return removed


def lock_free(path):
    """Return True when ``path`` exists and no live process holds an flock on it.

    The kernel releases a process's flocks when it ends, however it ends (SIGKILL included), so
    a lock file whose lock can be taken marks what a dead writer or reader left behind.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NOFOLLOW)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False     # a live process holds it
    finally:
        os.close(fd)     # the lock, if taken, goes with it
    return True


def _crc_patch(f, offset, value):
    f.seek(offset)
    f.write(struct.pack('<I', value))


def write_mcap_crcs(path):
    """Fill in the CRCs rosbags leaves at 0 in an mcap file it wrote, in place.

    MCAP specification (mcap.dev/spec): each Chunk's ``uncompressed_crc`` is the CRC-32 of its
    decompressed records; DataEnd's ``data_section_crc`` the CRC-32 of every byte from the
    file's start (magic included) to the DataEnd record; the Footer's ``summary_crc`` the CRC-32
    of the summary section through the Footer's ``summary_offset_start`` field. Sizes and offsets
    do not change, so the summary's indexes stay valid. Raises BagError on an unexpected layout.
    """
    magic = b'\x89MCAP0\r\n'
    footer_size = 1 + 8 + 8 + 8 + 4
    with open(path, 'r+b') as f:
        size = os.fstat(f.fileno()).st_size
        if f.read(8) != magic or size < 2 * len(magic) + footer_size:
            raise BagError(f'{path}: not an mcap file')
        data_crc = zlib.crc32(magic)
        pos = 8
        while True:
            head = f.read(9)
            if len(head) < 9:
                raise BagError(f'{path}: mcap file ends before its DataEnd record')
            opcode, length = struct.unpack('<BQ', head)
            if opcode == 0x0F:   # DataEnd: its CRC covers everything before it
                _crc_patch(f, pos + 9, data_crc)
                break
            body = bytearray(f.read(length))
            if len(body) < length:
                raise BagError(f'{path}: mcap record at {pos} is truncated')
            if opcode == 0x06:   # Chunk
                (name_len,) = struct.unpack_from('<I', body, 28)
                compression = bytes(body[32:32 + name_len]).decode()
                records = bytes(body[32 + name_len + 8:])
                if compression:
                    from rosbags.rosbag2.storage_mcap import decompress
                    (raw_size,) = struct.unpack_from('<Q', body, 16)
                    records = decompress(records, compression, raw_size, 0)
                struct.pack_into('<I', body, 24, zlib.crc32(records))
                _crc_patch(f, pos + 9 + 24, struct.unpack_from('<I', body, 24)[0])
                f.seek(pos + 9 + length)
            data_crc = zlib.crc32(head, data_crc)
            data_crc = zlib.crc32(body, data_crc)
            pos += 9 + length
        footer_at = size - len(magic) - footer_size
        f.seek(footer_at)
        footer = f.read(footer_size)
        opcode, _length, summary_start, _offsets = struct.unpack_from('<BQQQ', footer)
        if opcode != 0x02:
            raise BagError(f'{path}: mcap footer not where expected')
        start = summary_start or footer_at
        f.seek(start)
        summary_crc = zlib.crc32(f.read(footer_at + footer_size - 4 - start))
        _crc_patch(f, footer_at + footer_size - 4, summary_crc)


#: What the storage layer raises when the filesystem refuses (full, read-only, quota, EIO).
_STORAGE_ERRORS = (OSError, sqlite3.Error, WriterError)

#: An mcap Message record's opcode, length, channel id, sequence, log time and publish time.
_MCAP_MESSAGE = struct.Struct('<BQHIQQ')
_MCAP_MESSAGE_HEAD = _MCAP_MESSAGE.size - 9
#: rosbags' McapWriter closes its chunk once the chunk holds more than this many bytes.
_MCAP_CHUNK_BYTES = 2 ** 20


class _McapBatches:
    """rosbags' ``Writer.write`` and ``McapWriter.write`` for many messages, the same bytes.

    rosbags builds every mcap record field by field in a new BytesIO (about 15 us a message,
    most of a replay's own time). This packs each Message record with one struct call into
    rosbags' open chunk and keeps exactly the state rosbags keeps (per-connection counts,
    start and end times of the bag, the storage and the chunk, the chunk's message index),
    closing the chunk where rosbags closes it, so the file and metadata.yaml are rosbags'
    byte for byte (test/test_bag_writer.py writes both ways and compares). Used only for an
    uncompressed mcap writer whose internals look as expected (``usable``).
    """

    def __init__(self, writer):
        self.writer = writer
        self.storage = writer.storage

    @staticmethod
    def usable(writer):
        """Return True if ``writer`` (open) is an uncompressed rosbags mcap writer as known."""
        from rosbags.rosbag2.enums import CompressionMode
        from rosbags.rosbag2.storage_mcap import McapWriter
        storage = writer.storage
        chunk = getattr(storage, 'chunk', None)
        return (type(storage) is McapWriter
                and writer.compression_mode == CompressionMode.NONE
                and getattr(storage, 'compression', None) == ''
                and all(hasattr(writer, a) for a in ('counts', 'min_timestamp',
                                                     'max_timestamp'))
                and all(hasattr(storage, a) for a in ('message_start_time', 'message_end_time',
                                                      'channel_stats', 'close_chunk'))
                and all(hasattr(chunk, a) for a in ('message_start_time', 'message_end_time',
                                                    'bio', 'msgs')))

    def write(self, timestamp, items):
        """Write [(connection, data)] at log time ``timestamp``, in order."""
        writer, storage = self.writer, self.storage
        writer.min_timestamp = min(timestamp, writer.min_timestamp)
        writer.max_timestamp = max(timestamp, writer.max_timestamp)
        storage.message_start_time = min(timestamp, storage.message_start_time)
        storage.message_end_time = max(timestamp, storage.message_end_time)
        counts, stats, pack = writer.counts, storage.channel_stats, _MCAP_MESSAGE.pack
        chunk = storage.chunk
        for connection, data in items:
            cid = connection.id
            counts[cid] += 1
            stats[cid] += 1
            if timestamp < chunk.message_start_time:
                chunk.message_start_time = timestamp
            if timestamp > chunk.message_end_time:
                chunk.message_end_time = timestamp
            bio = chunk.bio
            chunk.msgs[cid].append((timestamp, bio.tell()))
            bio.write(pack(0x05, _MCAP_MESSAGE_HEAD + len(data), cid, 0, timestamp, timestamp))
            bio.write(data)
            if bio.tell() > _MCAP_CHUNK_BYTES:
                storage.close_chunk()
                chunk = storage.chunk


class AtomicBagWriter:
    """
    Write a bag into a hidden temporary directory beside ``path``; rename it there on success.

    On any failure (exception inside the ``with`` block, ``abort()``, or Terminated from
    ``process.signals_as_exceptions``) the temporary directory is removed, so no half-written bag
    that looks valid is ever left at ``path``. A run killed outright (SIGKILL, power loss) leaves
    its ``.NAME.partial-*`` directory; the next writer in the same directory removes it (see
    ``sweep_partials``). ``path`` must not exist (BagError otherwise, before anything is
    written). Every OS error (read-only or full filesystem, a name too long, no permission) is a
    BagError naming the path and the reason. mcap files are committed with their CRCs.
    """

    def __init__(self, path, storage='mcap'):
        self.path = Path(path)
        if storage not in STORAGES:
            raise BagError(f'unknown storage {storage!r} (choose from {sorted(STORAGES)})')
        parent = self.path.parent if str(self.path.parent) else Path('.')
        try:
            name_max = os.pathconf(parent, 'PC_NAME_MAX')
        except (OSError, ValueError):
            name_max = 255
        # rosbags names the storage file after the bag directory: NAME/NAME.mcap.
        longest = len(os.fsencode(self.path.name + STORAGE_SUFFIX[storage]))
        if longest > name_max:
            raise BagError(
                f'{self.path}: name too long ({longest} bytes with the suffix '
                f'{STORAGE_SUFFIX[storage]!r} of the storage files; this filesystem allows '
                f'{name_max})')
        staged = os.path.join(os.path.abspath(parent), self._partial_prefix() + 'x' * 8,
                              self.path.name, self.path.name + STORAGE_SUFFIX[storage])
        if storage == 'sqlite3' and len(os.fsencode(staged)) >= SQLITE_MAX_PATHNAME:
            raise BagError(
                f'{self.path}: path too long for sqlite3 ({len(os.fsencode(staged))} bytes '
                f'while writing; SQLite allows {SQLITE_MAX_PATHNAME - 1}): use a shorter name '
                'or --storage mcap')
        try:
            if os.path.lexists(self.path):
                raise BagError(f'{self.path}: output exists already, not overwriting')
            if not parent.is_dir():
                raise BagError(f'{self.path}: parent directory {parent} does not exist')
        except OSError as exc:
            raise self._error(exc, 'check the output path') from exc
        self.storage = storage
        self._parent = parent
        self._tmpdir = None
        self._lock_fd = None
        self._writer = None
        self._batches = None
        self._connections = {}

    def _partial_prefix(self):
        # The partial name carries (a bounded part of) the output name, so a user who finds one
        # knows what it was; the bound keeps it within NAME_MAX for any accepted output name.
        return f'.{self.path.name[:64]}{PARTIAL_TAG}'

    def _error(self, exc, doing):
        return BagError(f'{self.path}: cannot {doing} ({_os_reason(exc)})')

    def begin(self):
        """Create the temporary directory (holding its lock) and open the storage."""
        sweep_partials(self._parent)
        try:
            self._tmpdir = Path(tempfile.mkdtemp(prefix=self._partial_prefix(), dir=self._parent))
            self._lock_fd = os.open(self._tmpdir / PARTIAL_LOCK,
                                    os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX)
            # The storage file is named after the bag directory, so write under the final name.
            self._writer = Writer(self._tmpdir / self.path.name, version=METADATA_VERSION,
                                  storage_plugin=STORAGES[self.storage])
            self._writer.open()
            if self.storage == 'mcap' and _McapBatches.usable(self._writer):
                self._batches = _McapBatches(self._writer)
        except _STORAGE_ERRORS as exc:
            self.abort()
            raise self._error(exc, f'create the bag in {self._parent}') from exc
        return self

    def add_topic(self, topic, msgtype, offered_qos=QOS_STREAM):
        """Register ``topic`` (once); later ``write()`` calls name it by topic."""
        if topic not in self._connections:
            try:
                self._connections[topic] = self._writer.add_connection(
                    topic, msgtype, typestore=TYPESTORE, offered_qos_profiles=[offered_qos])
            except _STORAGE_ERRORS as exc:
                raise self._error(exc, f'register topic {topic}') from exc
        return self._connections[topic]

    def write(self, topic, timestamp, raw):
        """Write serialized bytes on a registered topic at log time ``timestamp`` (ns)."""
        try:
            self._writer.write(self._connections[topic], int(timestamp), raw)
        except _STORAGE_ERRORS as exc:
            raise self._error(exc, 'write') from exc

    def write_many(self, timestamp, messages):
        """Write [(topic, raw)] on registered topics at one log time ``timestamp`` (ns), in order.

        The bag is the one ``write`` would make message by message, written faster for mcap.
        """
        connections = self._connections
        try:
            if self._batches is not None:
                self._batches.write(int(timestamp),
                                    [(connections[topic], raw) for topic, raw in messages])
            else:
                for topic, raw in messages:
                    self._writer.write(connections[topic], int(timestamp), raw)
        except _STORAGE_ERRORS as exc:
            raise self._error(exc, 'write') from exc

    def commit(self):
        """Close the bag (with its CRCs, for mcap) and move it to its final path."""
        staged = self._tmpdir / self.path.name
        try:
            self._writer.close()
            self._writer = self._batches = None
            if self.storage == 'mcap':
                for mcap in staged.glob('*.mcap'):
                    write_mcap_crcs(mcap)
            if self.path.exists():
                raise BagError(f'{self.path}: appeared while writing, not overwriting')
            os.rename(staged, self.path)
        except _STORAGE_ERRORS as exc:
            raise self._error(exc, 'finish the bag') from exc
        self._release()

    def _release(self):
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def abort(self):
        """Drop everything written so far."""
        if self._writer is not None:
            try:
                self._writer.abort()
            except Exception:  # noqa: B902 - cleanup must not mask the original error
                pass
            self._writer = self._batches = None
        self._release()

    def __enter__(self):
        """Open on entry."""
        return self.begin()

    def __exit__(self, exc_type, *exc):
        """Commit on success, abort on error."""
        if exc_type is None:
            try:
                self.commit()
            except BaseException:
                self.abort()
                raise
        else:
            self.abort()
        return False
