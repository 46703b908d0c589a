"""
Read every bag rosbag2 writes (Foxy to Kilted) and account for every stored message.

``open_input_bag(path)`` opens a bag directory (metadata.yaml versions 1-9, sqlite3 or mcap
storage, split into several files, zstd FILE or MESSAGE compression) or a bare ``.db3`` /
``.mcap`` file, and returns an ``InputBag`` whose ``messages()`` yields every stored message of
the requested topics exactly once, decompressed, in log-time order.

How it matches rosbag2 rather than rosbags (see docs/bag_formats.md):

- Storage topics are matched to metadata.yaml by name and type only, as rosbag2's
  SequentialReader does. The offered QoS text matters only for playback (rosbag2's player
  adapts it), so a reindexed bag whose QoS text differs from the storage's is read in full.
- The messages the storage holds are counted when the bag is opened; a count that disagrees
  with metadata.yaml, a file listed twice, listed but missing, a storage topic the metadata
  does not list, an unknown compression: ``BagError`` naming both sides.
- The user's files are never written. A sqlite file with a ``-wal`` or ``-journal`` beside it
  (a recorder killed under the ``resilient`` preset) is copied with its journal into a private
  temporary directory and read there, so the committed-but-uncheckpointed messages in the WAL
  are read too; a clean sqlite file is opened ``immutable=1`` (no lock, no -shm created).
  FILE-compressed storage is decompressed into that private directory.

The private directory cleans up after itself, even after SIGKILL or a power cut, when no code
runs. It is ``$TMPDIR/hybrid_allocator_bag-<pid>-XXXXXXXX`` (mode 0700) holding
``.reader.lock``, ``flock``ed by its reader from before the directory gets that name (it is
renamed into place) until ``close()``; the kernel drops the lock when the process ends, however
it ends. The first bag a process opens removes every such directory of the same user whose
lock it can take: those of dead readers only, never a live reader's (``sweep_private_dirs``).
A decompressed mcap file is unlinked as soon as it is open (reading goes on through the open
file), so a killed reader leaves at most its copies of sqlite files (sqlite reopens them by
name, with their -wal and -shm) until that next open.
"""

import fcntl
import heapq
import os
from pathlib import Path
import shutil
import sqlite3
import struct
import sys
import tempfile
from typing import NamedTuple
import zlib

import yaml

from .bagio import BagError, lock_free

if sys.version_info >= (3, 14):  # pragma: no cover - stdlib zstd from 3.14 on
    from compression import zstd
else:
    from backports import zstd

METADATA_FILE = 'metadata.yaml'
METADATA_VERSIONS = range(1, 10)
STORAGE_SUFFIX = {'sqlite3': '.db3', 'mcap': '.mcap'}
SUFFIX_STORAGE = {v: k for k, v in STORAGE_SUFFIX.items()}
# rosbag2_compression: the only compressor plugin rosbag2 ships is zstd; the mode names are
# written as compression_mode_to_string() spells them (uppercase), '' / NONE when uncompressed.
COMPRESSION_FORMATS = ('', 'zstd')
COMPRESSION_MODES = ('', 'NONE', 'FILE', 'MESSAGE')
COMPRESSED_SUFFIX = '.zstd'
REINDEX_HINT = 'rebuild it with `ros2 bag reindex <bag directory> <storage id>`'


#: Name prefix of the private directories in $TMPDIR (then ``<pid>-`` and a random part).
PRIVATE_PREFIX = 'hybrid_allocator_bag-'
#: A file in every private directory, flock'ed by its reader while the directory is in use.
PRIVATE_LOCK = '.reader.lock'
_swept = False


def sweep_private_dirs(directory=None):
    """Remove the private directories of dead readers in ``directory`` ($TMPDIR); return them.

    A directory is removed only if it is this user's and its ``PRIVATE_LOCK`` can be taken (no
    live reader holds it). One without a lock file (a staging directory, ``.`` + prefix, whose
    reader was killed before the rename, or one killed while removing it) is removed when the
    pid in its name is gone.
    """
    directory = tempfile.gettempdir() if directory is None else directory
    removed = []
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return removed
    for entry in entries:
        staging = entry.name.startswith('.' + PRIVATE_PREFIX)
        if not (staging or entry.name.startswith(PRIVATE_PREFIX)):
            continue
        try:
            if not entry.is_dir(follow_symlinks=False) or \
                    entry.stat(follow_symlinks=False).st_uid != os.getuid():
                continue
        except OSError:
            continue
        lock = os.path.join(entry.path, PRIVATE_LOCK)
        if os.path.lexists(lock):
            if not lock_free(lock):
                continue
        elif _pid_alive(entry.name.lstrip('.')[len(PRIVATE_PREFIX):].split('-', 1)[0]):
            continue
        shutil.rmtree(entry.path, ignore_errors=True)
        removed.append(Path(entry.path))
    return removed


def _pid_alive(text):
    try:
        os.kill(int(text), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:
        return True
    return True


def _private_directory():
    """Create a private directory; return (path, fd holding its lock)."""
    staging = tempfile.mkdtemp(prefix=f'.{PRIVATE_PREFIX}{os.getpid()}-')
    fd = None
    try:
        fd = os.open(os.path.join(staging, PRIVATE_LOCK),
                     os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
        # Under its final name only once locked: a sweep never sees it unlocked.
        path = os.path.join(os.path.dirname(staging), os.path.basename(staging)[1:])
        os.rename(staging, path)
    except BaseException:
        if fd is not None:
            os.close(fd)
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return path, fd


class TopicInfo(NamedTuple):
    """A topic of the bag: its name, its type, and how many messages the storage holds."""

    name: str
    msgtype: str
    count: int


class _StorageTopic(NamedTuple):
    name: str
    msgtype: str
    serialization_format: str


def _zstd_decompress(data, where):
    try:
        return zstd.decompress(data)
    except zstd.ZstdError as exc:
        raise BagError(f'{where}: not a valid zstd frame ({exc})') from exc


# ---------------------------------------------------------------------------------- sqlite3

class _SqliteFile:
    """One sqlite3 storage file (rosbag2_storage_sqlite3, schema versions 1-4, read-only)."""

    def __init__(self, path, open_path, private_dir):
        self.path = path
        self.db = None
        try:
            self._open(path, Path(open_path), private_dir)
        except BaseException:
            self.close()
            raise

    def _open(self, path, open_path, private_dir):
        journals = [Path(f'{open_path}{s}') for s in ('-wal', '-journal')]
        journals = [j for j in journals if j.exists()]
        if journals:
            # rosbags opens immutable=1, which ignores the WAL; a normal open would write the
            # user's directory (checkpoint, -shm). A private copy keeps both promises.
            copy = Path(private_dir()) / open_path.name
            try:
                if open_path != copy:
                    shutil.copyfile(open_path, copy)
                for journal in journals:
                    shutil.copyfile(journal, f'{copy}{journal.name[len(open_path.name):]}')
            except OSError as exc:
                raise BagError(f'{path}: cannot copy it and its {journals[0].name} to '
                               f'{copy.parent} to read the journal ({exc})') from exc
            uri = f'{copy.as_uri()}?mode=rw'
        else:
            uri = f'{open_path.resolve().as_uri()}?mode=ro&immutable=1'
        try:
            self.db = sqlite3.connect(uri, uri=True)
            tables = {r[0] for r in self.db.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table'")}
        except sqlite3.Error as exc:
            raise BagError(f'{path}: not a readable sqlite3 bag file ({exc})') from exc
        if not {'topics', 'messages'} <= tables:
            raise BagError(f'{path}: sqlite3 file without the rosbag2 tables topics/messages '
                           f'(has {sorted(tables)})')
        try:
            cols = [r[1] for r in self.db.execute('PRAGMA table_info(topics)')]
            fmt = 'serialization_format' if 'serialization_format' in cols else "'cdr'"
            self.topics = {
                row[0]: _StorageTopic(row[1], row[2], row[3]) for row in self.db.execute(
                    f'SELECT id, name, type, {fmt} FROM topics')}
            self.counts = dict(self.db.execute(
                'SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id'))
            self.start, self.end = self.db.execute(
                'SELECT MIN(timestamp), MAX(timestamp) FROM messages').fetchone()
        except sqlite3.Error as exc:
            raise BagError(f'{path}: damaged sqlite3 bag file ({exc})') from exc
        orphans = set(self.counts) - set(self.topics)
        if orphans:
            raise BagError(f'{path}: {sum(self.counts[i] for i in orphans)} messages with '
                           f'topic_id {sorted(orphans)} not in the topics table')

    def messages(self, topic_ids):
        """Yield (timestamp, topic_id, data), ties in insertion (id) order."""
        if not topic_ids:
            return
        marks = ','.join('?' * len(topic_ids))
        try:
            for topic_id, timestamp, data in self.db.execute(
                    f'SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN '
                    f'({marks}) ORDER BY timestamp, id', sorted(topic_ids)):
                yield timestamp, topic_id, bytes(data)
        except sqlite3.Error as exc:
            raise BagError(f'{self.path}: damaged sqlite3 bag file ({exc})') from exc

    def close(self):
        if self.db is not None:
            self.db.close()
            self.db = None


# ------------------------------------------------------------------------------------- mcap

MCAP_MAGIC = b'\x89MCAP0\r\n'
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_DATA_END = 0x0F
_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')
_MSG_HEAD = struct.Struct('<HIQQ')
_CHUNK_HEAD = struct.Struct('<QQQI')


def _mcap_str(buf, pos):
    (n,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + n
    if end > len(buf):
        raise ValueError('string runs past its record')
    return bytes(buf[pos + 4:end]).decode(), end


def _mcap_records(buf, pos, end):
    """Yield (opcode, start, stop) of the records in buf[pos:end]."""
    while pos < end:
        if pos + 9 > end:
            raise ValueError(f'truncated record header at byte {pos}')
        op = buf[pos]
        (length,) = _U64.unpack_from(buf, pos + 1)
        start = pos + 9
        stop = start + length
        if stop > end:
            raise ValueError(f'record 0x{op:02x} at byte {pos} runs past the end')
        yield op, start, stop
        pos = stop


class _McapFile:
    """
    One mcap storage file (rosbag2_storage_mcap), read record by record from disk.

    The whole data section is scanned when the file is opened (every chunk decompressed and its
    CRC checked), so the counts are what the file holds, not what its Statistics record claims.
    Memory holds one chunk at a time (plus the offsets of unchunked messages, for the
    ``fastwrite`` preset), never the file.
    """

    def __init__(self, path, open_path):
        self.path = path
        try:
            self.file = open(open_path, 'rb')
            self.size = os.fstat(self.file.fileno()).st_size
        except OSError as exc:
            raise BagError(f'{path}: cannot read ({exc.strerror})') from exc
        self.schemas, self.channels = {}, {}
        self.topics, self.counts = {}, {}
        self.blocks = []        # (start_time, end_time, offset, length); length -1: a message
        self.start = self.end = None
        try:
            self._scan()
        except (ValueError, struct.error, UnicodeDecodeError) as exc:
            self.close()
            raise BagError(f'{path}: damaged mcap file ({exc})') from exc
        except BaseException:
            self.close()
            raise

    def _read(self, offset, size):
        self.file.seek(offset)
        data = self.file.read(size)
        if len(data) != size:
            raise ValueError(f'truncated at byte {offset}: {len(data)} of {size} bytes')
        return data

    def _scan(self):
        if self._read(0, 8) != MCAP_MAGIC:
            raise ValueError('no mcap magic at the start')
        pos = 8
        while pos < self.size:
            head = self.file.read(9)
            if len(head) == 8 and head == MCAP_MAGIC[:8]:
                break
            if len(head) != 9:
                raise ValueError(f'truncated record header at byte {pos}')
            op = head[0]
            (length,) = _U64.unpack_from(head, 1)
            start = pos + 9
            if start + length > self.size:
                raise ValueError(f'record 0x{op:02x} at byte {pos} runs past the end')
            if op == OP_CHUNK:
                data = self._chunk_data(self._read(start, length), start)
                t_min = t_max = None
                for rop, s, e in _mcap_records(data, 0, len(data)):
                    if rop == OP_MESSAGE:
                        t = self._count(data, s)
                        t_min = t if t_min is None else min(t_min, t)
                        t_max = t if t_max is None else max(t_max, t)
                    elif rop in (OP_SCHEMA, OP_CHANNEL):
                        self._definition(rop, data, s)
                if t_min is not None:
                    self.blocks.append((t_min, t_max, start, length))
            elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                body = self._read(start, length)
                if op == OP_MESSAGE:
                    t = self._count(body, 0)
                    self.blocks.append((t, t, start, -length))
                else:
                    self._definition(op, body, 0)
            elif op in (OP_DATA_END, OP_FOOTER):
                break
            pos = start + length
            self.file.seek(pos)

    def _chunk_data(self, body, where):
        _t0, _t1, size, crc = _CHUNK_HEAD.unpack_from(body, 0)
        compression, pos = _mcap_str(body, _CHUNK_HEAD.size)
        (length,) = _U64.unpack_from(body, pos)
        if pos + 8 + length > len(body):
            raise ValueError(f'chunk at byte {where} runs past its record')
        data = body[pos + 8:pos + 8 + length]
        if compression == 'zstd':
            data = _zstd_decompress(data, f'{self.path}: chunk at byte {where}')
        elif compression == 'lz4':
            import lz4.frame
            data = lz4.frame.decompress(data)
        elif compression != '':
            raise BagError(f'{self.path}: chunk at byte {where} uses compression '
                           f'{compression!r} (known: zstd, lz4, none)')
        if len(data) != size:
            raise ValueError(f'chunk at byte {where} holds {len(data)} bytes, header says {size}')
        if crc and zlib.crc32(data) != crc:
            raise ValueError(f'chunk at byte {where}: CRC mismatch (damaged file)')
        return data

    def _definition(self, op, buf, start):
        (rec_id,) = _U16.unpack_from(buf, start)
        if op == OP_SCHEMA:
            self.schemas[rec_id] = _mcap_str(buf, start + 2)[0]
            return
        (schema_id,) = _U16.unpack_from(buf, start + 2)
        topic, pos = _mcap_str(buf, start + 4)
        encoding, pos = _mcap_str(buf, pos)
        if schema_id not in self.schemas:
            raise ValueError(f'channel {rec_id} ({topic}) names unknown schema {schema_id}')
        self.channels[rec_id] = _StorageTopic(topic, self.schemas[schema_id], encoding)

    def _count(self, buf, start):
        channel, _seq, log_time, _pub = _MSG_HEAD.unpack_from(buf, start)
        if channel not in self.channels:
            raise ValueError(f'message at byte {start} on unknown channel {channel}')
        self.topics[channel] = self.channels[channel]
        self.counts[channel] = self.counts.get(channel, 0) + 1
        self.start = log_time if self.start is None else min(self.start, log_time)
        self.end = log_time if self.end is None else max(self.end, log_time)
        return log_time

    def messages(self, channel_ids):
        """
        Yield (log_time, channel_id, data) in log-time order, ties in file order.

        Blocks (chunks, or unchunked messages) are visited by start time; a message is yielded
        once no later block can hold an earlier one, so memory holds only overlapping chunks.
        """
        heap = []
        try:
            for t0, _t1, offset, length in sorted(self.blocks, key=lambda b: (b[0], b[2])):
                while heap and heap[0][:2] < (t0, offset):
                    item = heapq.heappop(heap)
                    yield item[0], item[3], item[4]
                if length < 0:
                    data = self._read(offset, -length)
                    records = [(0, len(data))]
                else:
                    data = self._chunk_data(self._read(offset, length), offset)
                    records = [(s, e) for op, s, e in _mcap_records(data, 0, len(data))
                               if op == OP_MESSAGE]
                for index, (s, e) in enumerate(records):
                    channel, _seq, log_time, _pub = _MSG_HEAD.unpack_from(data, s)
                    if channel in channel_ids:
                        heapq.heappush(heap, (log_time, offset, index, channel,
                                              bytes(data[s + _MSG_HEAD.size:e])))
        except (ValueError, struct.error, OSError) as exc:
            raise BagError(f'{self.path}: damaged mcap file ({exc})') from exc
        while heap:
            item = heapq.heappop(heap)
            yield item[0], item[3], item[4]

    def close(self):
        self.file.close()


# -------------------------------------------------------------------------------- metadata

def _load_metadata(path):
    try:
        with open(path, 'rb') as f:
            doc = yaml.safe_load(f)
    except OSError as exc:
        raise BagError(f'{path}: cannot read ({exc.strerror})') from exc
    except yaml.YAMLError as exc:
        raise BagError(f'{path}: not valid YAML ({exc})') from exc
    info = doc.get('rosbag2_bagfile_information') if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise BagError(f'{path}: no rosbag2_bagfile_information mapping')
    version = info.get('version')
    if version not in METADATA_VERSIONS:
        raise BagError(f'{path}: metadata version {version!r} unknown '
                       f'(rosbag2 writes 1-{METADATA_VERSIONS[-1]})')
    for key in ('storage_identifier', 'relative_file_paths', 'message_count',
                'topics_with_message_count'):
        if key not in info:
            raise BagError(f'{path}: metadata version {version} without {key}')
    return info


def _metadata_topics(info, path):
    topics = {}
    for entry in info['topics_with_message_count'] or []:
        try:
            meta = entry['topic_metadata']
            name, msgtype = meta['name'], meta['type']
            fmt = meta.get('serialization_format', 'cdr')
            count = int(entry['message_count'])
        except (KeyError, TypeError, ValueError) as exc:
            raise BagError(f'{path}: malformed topics_with_message_count entry {entry!r}') \
                from exc
        if name in topics and topics[name][0] != msgtype:
            raise BagError(f'{path}: topic {name} listed with two types, '
                           f'{topics[name][0]} and {msgtype}')
        old = topics.get(name, (msgtype, fmt, 0))
        topics[name] = (msgtype, fmt, old[2] + count)
    return topics


def _compression(info, path):
    fmt = info.get('compression_format', '') or ''
    mode = (info.get('compression_mode', '') or '').upper()
    if fmt not in COMPRESSION_FORMATS:
        raise BagError(f'{path}: unknown compression_format {fmt!r} (rosbag2 ships zstd)')
    if mode not in COMPRESSION_MODES:
        raise BagError(f'{path}: unknown compression_mode {mode!r} (FILE, MESSAGE or none)')
    if mode in ('', 'NONE'):
        return ''
    if not fmt:
        raise BagError(f'{path}: compression_mode {mode} without a compression_format')
    return mode


def _resolve_files(directory, info, path):
    rels = info['relative_file_paths'] or []
    if not rels:
        raise BagError(f'{path}: metadata lists no storage file (relative_file_paths is empty)')
    files = []
    for rel in rels:
        rel = Path(str(rel))
        candidates = [directory / rel]
        # Metadata before version 4 (and Foxy/Galactic's compression writer) prefix the bag
        # directory: rosbag2's resolve_relative_paths() reads those relative to the parent
        # directory, which fails once the bag is renamed; the file's own name in the bag
        # directory is the last resort (as rosbags does).
        if len(rel.parts) > 1:
            candidates.insert(0 if info['version'] < 4 else 1, directory.parent / rel)
            candidates.append(directory / rel.name)
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise BagError(f'{path}: lists {rel}, which does not exist in {directory}')
        files.append(found)
    seen = {}
    for listed, found in zip(rels, files):
        key = os.path.realpath(found)
        if key in seen:
            raise BagError(f'{path}: lists the file {found.name} twice '
                           f'({seen[key]!r} and {listed!r})')
        seen[key] = listed
    return files


# ------------------------------------------------------------------------------------ bags

class InputBag:
    """
    A rosbag2 bag opened for reading (see ``open_input_bag``).

    Attributes: ``path``, ``storage`` ('sqlite3' | 'mcap'), ``files`` (list of Path, as the
    user has them), ``start_time`` / ``end_time`` (ns, of the stored messages; 0 if none),
    ``topics`` ({name: TopicInfo}), ``metadata_version`` (None for a bare file),
    ``compression`` ('' | 'FILE' | 'MESSAGE').
    """

    def __init__(self, path):
        self.path = Path(path)
        self.metadata_version = None
        self.compression = ''
        self._private = None
        self._private_fd = None
        self._storages = []
        self._formats = {}
        global _swept
        if not _swept:
            _swept = True
            sweep_private_dirs()
        try:
            self._open()
        except OSError as exc:
            self.close()
            raise BagError(f'{self.path}: cannot read ({exc})') from exc
        except BaseException:
            self.close()
            raise

    def _private_dir(self):
        if self._private is None:
            self._private, self._private_fd = _private_directory()
        return self._private

    def _open(self):
        path = self.path
        if not path.exists():
            raise BagError(f'{path}: no such bag')
        if path.is_dir():
            meta_path = path / METADATA_FILE
            if not meta_path.is_file():
                stored = sorted(p.name for p in path.iterdir()
                                if p.suffix in SUFFIX_STORAGE or p.name.endswith(
                                    tuple(s + COMPRESSED_SUFFIX for s in SUFFIX_STORAGE)))
                raise BagError(f'{path}: no {METADATA_FILE} (storage files: '
                               f'{stored or "none"}); {REINDEX_HINT}')
            info = _load_metadata(meta_path)
            self.metadata_version = info['version']
            self.storage = info['storage_identifier']
            if self.storage not in STORAGE_SUFFIX:
                raise BagError(f'{meta_path}: storage_identifier {self.storage!r} unknown '
                               f'(known: {sorted(STORAGE_SUFFIX)})')
            self.compression = _compression(info, meta_path)
            self.files = _resolve_files(path, info, meta_path)
            expected = _metadata_topics(info, meta_path)
            self._open_storages()
            self._check(expected, info, meta_path)
        else:
            self._open_bare()

    def _open_bare(self):
        path = self.path
        name = path.name
        if name.endswith(COMPRESSED_SUFFIX):
            raise BagError(f'{path}: a compressed storage file on its own; the compression '
                           f'is recorded in the metadata of its bag: pass the directory, '
                           f'or {REINDEX_HINT}')
        if path.suffix not in SUFFIX_STORAGE:
            raise BagError(f'{path}: neither a bag directory nor a .db3 / .mcap file')
        if (path.parent / METADATA_FILE).is_file():
            raise BagError(f'{path}: part of the bag {path.parent} (it has {METADATA_FILE}, '
                           'which may list more files): pass the directory')
        stem = path.stem.rpartition('_')
        if stem[1] and stem[2].isdigit():
            siblings = sorted(p.name for p in path.parent.glob(f'{stem[0]}_*{path.suffix}')
                              if p != path and p.stem.rpartition('_')[2].isdigit())
            if siblings:
                raise BagError(f'{path}: one file of a split bag ({siblings} beside it) '
                               f'without {METADATA_FILE}; {REINDEX_HINT}')
        self.storage = SUFFIX_STORAGE[path.suffix]
        self.files = [path]
        self._open_storages()
        self._check(None, None, path)

    def _open_storages(self):
        for path in self.files:
            open_path = path
            if self.compression == 'FILE':
                if not path.name.endswith(COMPRESSED_SUFFIX):
                    raise BagError(f'{path}: FILE compression, but the file is not named '
                                   f'*{COMPRESSED_SUFFIX}')
                open_path = Path(self._private_dir()) / path.name[:-len(COMPRESSED_SUFFIX)]
                try:
                    with zstd.open(path, 'rb') as src, open(open_path, 'wb') as dst:
                        shutil.copyfileobj(src, dst, 1 << 20)
                except zstd.ZstdError as exc:
                    raise BagError(f'{path}: not a valid zstd file ({exc})') from exc
                except OSError as exc:
                    raise BagError(f'{path}: cannot decompress ({exc})') from exc
            suffix = STORAGE_SUFFIX[self.storage]
            if open_path.suffix != suffix:
                wanted = suffix + (COMPRESSED_SUFFIX if self.compression == 'FILE' else '')
                raise BagError(f'{path}: a {self.storage} bag file should be named *{wanted}')
            if self.storage == 'sqlite3':
                self._storages.append(_SqliteFile(path, open_path, self._private_dir))
            else:
                self._storages.append(_McapFile(path, open_path))
                if open_path != path:
                    os.unlink(open_path)   # read through the open file; nothing to leave

    def _check(self, expected, info, where):
        found = {}
        for storage in self._storages:
            for sid, topic in storage.topics.items():
                count = storage.counts.get(sid, 0)
                old = found.get(topic.name)
                if old is not None and old[0] != topic.msgtype:
                    raise BagError(f'{storage.path}: topic {topic.name} stored with two types, '
                                   f'{old[0]} and {topic.msgtype}')
                found[topic.name] = (topic.msgtype, topic.serialization_format,
                                     count + (old[2] if old else 0))
                self._formats[topic.name] = topic.serialization_format
        if expected is not None:
            for name, (msgtype, _fmt, count) in expected.items():
                stored = found.get(name)
                if stored is None:
                    if count:
                        raise BagError(f'{where}: topic {name} ({msgtype}): metadata says '
                                       f'{count} messages, the storage holds none')
                    found[name] = (msgtype, _fmt, 0)
                    continue
                if stored[0] != msgtype:
                    raise BagError(f'{where}: topic {name} is {msgtype} in the metadata, '
                                   f'{stored[0]} in the storage')
                if stored[2] != count:
                    raise BagError(f'{where}: topic {name}: metadata says {count} messages, '
                                   f'the storage holds {stored[2]}')
            extra = {n: v for n, v in found.items() if n not in expected and v[2]}
            if extra:
                listing = ', '.join(f'{n} ({v[0]}, {v[2]} messages)' for n, v in extra.items())
                raise BagError(f'{where}: the storage holds topics the metadata does not list: '
                               f'{listing}; {REINDEX_HINT}')
            self._check_files(info, where)
            total = sum(v[2] for v in found.values())
            if int(info['message_count']) != total:
                raise BagError(f'{where}: metadata says {info["message_count"]} messages in '
                               f'all, the storage holds {total}')
        self.topics = {n: TopicInfo(n, v[0], v[2]) for n, v in found.items()}
        times = [(s.start, s.end) for s in self._storages if s.start is not None]
        self.start_time = min(t[0] for t in times) if times else 0
        self.end_time = max(t[1] for t in times) if times else 0

    def _check_files(self, info, where):
        """Metadata 5+ also count per file (``files``): check those against each storage."""
        # FILE compression renames relative_file_paths only: files keeps the storage name.
        def plain(name):
            return name[:-len(COMPRESSED_SUFFIX)] if name.endswith(COMPRESSED_SUFFIX) else name
        stored = {plain(Path(s.path).name): sum(s.counts.values()) for s in self._storages}
        for entry in info.get('files') or []:
            try:
                name, count = plain(Path(str(entry['path'])).name), int(entry['message_count'])
            except (KeyError, TypeError, ValueError) as exc:
                raise BagError(f'{where}: malformed files entry {entry!r}') from exc
            if name not in stored:
                raise BagError(f'{where}: files lists {name}, which relative_file_paths '
                               f'does not ({sorted(stored)})')
            if stored[name] != count:
                raise BagError(f'{where}: file {name}: metadata says {count} messages, the '
                               f'storage holds {stored[name]}')

    def messages(self, topic_names):
        """
        Yield (topic, timestamp_ns, raw_cdr_bytes) of ``topic_names`` in log-time order.

        Ties keep storage order (file, then insertion). Every stored message is yielded once;
        MESSAGE-compressed data is decompressed. An unknown topic name is a BagError.
        """
        names = set(topic_names)
        unknown = names - set(self.topics)
        if unknown:
            raise BagError(f'{self.path}: no topic {sorted(unknown)} (has {sorted(self.topics)})')
        for name in names:
            fmt = self._formats.get(name, 'cdr')
            if fmt != 'cdr':
                raise BagError(f'{self.path}: topic {name} is serialized as {fmt!r}, not cdr')
        streams = []
        for index, storage in enumerate(self._storages):
            ids = {sid: t.name for sid, t in storage.topics.items() if t.name in names}
            streams.append(_tagged(storage.messages(ids), index))
        message_mode = self.compression == 'MESSAGE'
        for t, index, sid, data in heapq.merge(*streams, key=lambda m: (m[0], m[1])):
            storage = self._storages[index]
            if message_mode:
                data = _zstd_decompress(data, f'{storage.path}: message at t={t}')
            yield storage.topics[sid].name, t, data

    def close(self):
        """Close the storage files and remove the private copies."""
        for storage in self._storages:
            storage.close()
        self._storages = []
        if self._private is not None:
            shutil.rmtree(self._private, ignore_errors=True)
            self._private = None
        if self._private_fd is not None:
            os.close(self._private_fd)   # after the removal: a sweep never races it
            self._private_fd = None

    def __enter__(self):
        """Use as a context manager."""
        return self

    def __exit__(self, *exc):
        """Close on exit."""
        self.close()
        return False


def _tagged(stream, index):
    for t, sid, data in stream:
        yield t, index, sid, data


def open_input_bag(path):
    """
    Open a rosbag2 bag directory or a bare .db3 / .mcap file for reading.

    Raises BagError (the tools' exit 2) naming what is wrong: no metadata.yaml in a directory
    (suggesting ``ros2 bag reindex``), a metadata file listing no file, a file twice or a
    missing one, counts that disagree with the storage, unknown compression, damaged storage.
    """
    return InputBag(path)
