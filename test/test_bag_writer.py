"""bagio.AtomicBagWriter: OS errors are BagErrors, no partial output survives, mcap with CRCs."""

import errno
import os
from pathlib import Path
import signal
import struct
import subprocess
import sys
import zlib

from hybrid_allocator_ros.bag import bagio
from hybrid_allocator_ros.bag.bagio import AtomicBagWriter, BagError
from process_util import default_signals, STOP_SIGNALS
import pytest

WRENCH_RAW = bagio.serialize(bagio.make_wrench(1.0, -2.0, 0.5), bagio.WRENCH)


def _write(path, storage='mcap', count=200):
    with AtomicBagWriter(path, storage) as w:
        w.add_topic('/wrench_cmd', bagio.WRENCH)
        for k in range(count):
            w.write('/wrench_cmd', 1_000_000 + 1000 * k, WRENCH_RAW)


def _partials(directory):
    return [p.name for p in Path(directory).iterdir() if bagio.PARTIAL_TAG in p.name]


def _mcap_records(path, validate=True):
    from mcap.stream_reader import StreamReader
    with open(path, 'rb') as f:
        return list(StreamReader(f, emit_chunks=True, validate_crcs=validate).records)


def test_mcap_is_written_with_crcs_an_independent_reader_checks(tmp_path):
    pytest.importorskip('mcap', reason='the mcap package (requirements.txt) is the reference')
    from mcap.records import Chunk, DataEnd, Footer
    from mcap.stream_reader import breakup_chunk
    # Two chunks at least (rosbags closes a chunk past 1 MiB): every chunk gets its own CRC.
    _write(tmp_path / 'out', count=40000)
    mcap = tmp_path / 'out' / 'out.mcap'
    records = _mcap_records(mcap)
    chunks = [r for r in records if isinstance(r, Chunk)]
    assert len(chunks) >= 2
    for chunk in chunks:
        assert chunk.uncompressed_crc != 0
        breakup_chunk(chunk, validate_crc=True)   # raises on a wrong CRC
    (data_end,) = [r for r in records if isinstance(r, DataEnd)]
    (footer,) = [r for r in records if isinstance(r, Footer)]
    assert data_end.data_section_crc != 0
    # The footer's summary CRC as the MCAP spec defines it: the summary section through the
    # footer's summary_offset_start field.
    blob = mcap.read_bytes()
    footer_at = len(blob) - 8 - 29
    assert footer.summary_crc == zlib.crc32(blob[footer.summary_start:footer_at + 25])
    # rosbags (another reader) still reads every message.
    reader = bagio.open_reader(tmp_path / 'out')
    assert reader.message_count == 40000
    reader.close()


def test_a_damaged_mcap_fails_the_crc_check(tmp_path):
    pytest.importorskip('mcap', reason='the mcap package (requirements.txt) is the reference')
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk, CRCValidationError
    # The CRC check is real: one flipped payload byte inside a chunk is caught.
    _write(tmp_path / 'out')
    mcap = tmp_path / 'out' / 'out.mcap'
    blob = bytearray(mcap.read_bytes())
    at = blob.index(WRENCH_RAW) + 5
    blob[at] ^= 0xFF
    mcap.write_bytes(bytes(blob))
    with pytest.raises(CRCValidationError):
        for record in _mcap_records(mcap):
            if isinstance(record, Chunk):
                breakup_chunk(record, validate_crc=True)


def test_read_only_directory_is_a_bag_error_naming_path_and_reason(tmp_path):
    target = tmp_path / 'ro'
    target.mkdir()
    if os.geteuid() == 0:
        # root ignores permission bits: make the directory immutable instead (ext4 etc.).
        if subprocess.run(['chattr', '+i', str(target)], capture_output=True).returncode:
            pytest.skip('running as root on a filesystem without chattr +i')
    else:
        target.chmod(0o555)
    try:
        with pytest.raises(BagError) as info:
            _write(target / 'out')
        message = str(info.value)
        assert str(target / 'out') in message
        assert ('Permission denied' in message or 'Operation not permitted' in message
                or 'Read-only file system' in message)
        assert list(target.iterdir()) == []
    finally:
        if os.geteuid() == 0:
            subprocess.run(['chattr', '-i', str(target)], check=True)
        else:
            target.chmod(0o755)


@pytest.mark.parametrize('storage', sorted(bagio.STORAGES))
def test_a_300_character_name_is_refused_before_anything_is_written(tmp_path, storage):
    path = tmp_path / ('b' * 300)
    with pytest.raises(BagError, match='too long') as info:
        _write(path, storage)
    assert str(path) in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_the_longest_names_the_storages_allow_still_work(tmp_path):
    # mcap: NAME/NAME.mcap within NAME_MAX (255); one byte more is refused.
    _write(tmp_path / ('c' * 250), 'mcap', count=3)
    with pytest.raises(BagError, match='name too long'):
        _write(tmp_path / ('d' * 251), 'mcap', count=3)
    # sqlite3: the whole path while writing must stay below SQLite's 512 bytes.
    room = 511 - len(str(tmp_path)) - len('/..partial-xxxxxxxx//.db3-journal')
    name = 'e' * ((room - 64) // 2)
    _write(tmp_path / name, 'sqlite3', count=3)
    with pytest.raises(BagError, match='too long for sqlite3'):
        _write(tmp_path / (name + 'ff'), 'sqlite3', count=3)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(['c' * 250, name])


FILE_LIMIT = """
import resource, signal, sys
from hybrid_allocator_ros.bag import bagio
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # EFBIG instead of death, as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
raw = bagio.serialize(bagio.make_wrench(1, 2, 3), bagio.WRENCH)
try:
    with bagio.AtomicBagWriter(sys.argv[1], sys.argv[2]) as w:
        w.add_topic('/wrench_cmd', bagio.WRENCH)
        for k in range(50000):
            w.write('/wrench_cmd', k, raw)
except bagio.BagError as exc:
    print(exc)
    sys.exit(2)
"""


@pytest.mark.parametrize('storage', sorted(bagio.STORAGES))
def test_a_filesystem_that_refuses_more_bytes_is_a_bag_error(tmp_path, storage):
    # A real kernel refusal (RLIMIT_FSIZE: EFBIG, what a quota or a full disk looks like to the
    # writer) in a child process: a BagError naming the path, no partial directory left.
    out = tmp_path / 'out'
    res = subprocess.run([sys.executable, '-c', FILE_LIMIT, str(out), storage],
                         capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    assert res.returncode == 2, res.stderr
    assert str(out) in res.stdout
    assert any(w in res.stdout.lower() for w in ('too large', 'full', 'disk i/o error'))
    assert list(tmp_path.iterdir()) == []


def test_no_space_left_is_a_bag_error(tmp_path, monkeypatch):
    from rosbags.rosbag2 import storage_mcap
    real = storage_mcap.write_record

    def full_disk(bio, op_, record):
        if op_ == 0x06:   # the first chunk going to disk
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(bio, op_, record)

    monkeypatch.setattr(storage_mcap, 'write_record', full_disk)
    with pytest.raises(BagError, match='No space left on device') as info:
        _write(tmp_path / 'out')
    assert str(tmp_path / 'out') in str(info.value)
    assert list(tmp_path.iterdir()) == []


WRITER = """
import sys, time
from hybrid_allocator_ros.bag import bagio
from hybrid_allocator_ros.process import signals_as_exceptions
raw = bagio.serialize(bagio.make_wrench(1, 2, 3), bagio.WRENCH)
with signals_as_exceptions():
    try:
        with bagio.AtomicBagWriter(sys.argv[1], 'mcap') as w:
            w.add_topic('/wrench_cmd', bagio.WRENCH)
            w.write('/wrench_cmd', 0, raw)
            print('writing', flush=True)
            time.sleep(60)
    except KeyboardInterrupt:
        sys.exit(130)
"""


def _start_writer(out):
    proc = subprocess.Popen([sys.executable, '-c', WRITER, str(out)], stdout=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)),
                            preexec_fn=default_signals)
    assert proc.stdout.readline().strip() == 'writing'
    return proc


@pytest.mark.parametrize('sig', STOP_SIGNALS)
def test_a_signal_leaves_no_partial_output(tmp_path, sig):
    proc = _start_writer(tmp_path / 'out')
    assert len(_partials(tmp_path)) == 1
    proc.send_signal(sig)
    assert proc.wait(timeout=30) == 130
    assert list(tmp_path.iterdir()) == []


def test_after_sigkill_the_next_writer_removes_the_partial_but_not_a_live_one(tmp_path):
    live = _start_writer(tmp_path / 'live')
    killed = _start_writer(tmp_path / 'killed')
    try:
        killed.kill()
        killed.wait()
        assert len(_partials(tmp_path)) == 2
        _write(tmp_path / 'next', count=3)
        # The killed writer's partial is gone, the live writer's is untouched.
        left = _partials(tmp_path)
        assert len(left) == 1 and left[0].startswith('.live.partial-')
        assert (tmp_path / 'next').is_dir()
    finally:
        live.send_signal(signal.SIGTERM)
        live.wait(timeout=30)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['next']


def test_existing_output_and_missing_parent_are_refused(tmp_path):
    (tmp_path / 'out').mkdir()
    with pytest.raises(BagError, match='exists already'):
        AtomicBagWriter(tmp_path / 'out')
    with pytest.raises(BagError, match='does not exist'):
        AtomicBagWriter(tmp_path / 'nowhere' / 'out')
    assert struct.calcsize('<BQQQI') == 29   # the footer layout write_mcap_crcs patches


def _mixed_messages(count):
    """Yield (timestamp, [(topic, raw)]): four topics, unequal sizes, times not monotonic."""
    setpoints = bytes(range(48))
    demands = bytes(range(76))
    for k in range(count):
        # Every 7th batch goes back in time (a late unsolicited message), every 5th is one
        # message alone: chunk and bag start / end times must follow rosbags' own updates.
        stamp = 5_000_000_000 + 10_000_000 * k - (30_000_000 if k % 7 == 3 else 0)
        batch = [('/wrench_cmd', WRENCH_RAW), ('/thruster_setpoints', setpoints[:44 + k % 5]),
                 ('/thruster_demands', demands), ('/wrench_achieved', WRENCH_RAW)]
        yield stamp, batch[:1] if k % 5 == 0 else batch


def _write_mixed(path, count, batched):
    path.parent.mkdir(parents=True, exist_ok=True)
    with AtomicBagWriter(path) as w:
        for topic, msgtype in (('/wrench_cmd', bagio.WRENCH),
                               ('/thruster_setpoints', bagio.INT16_ARRAY),
                               ('/thruster_demands', bagio.FLOAT64_ARRAY),
                               ('/wrench_achieved', bagio.WRENCH)):
            w.add_topic(topic, msgtype)
        if batched:
            assert w._batches is not None or not bagio._McapBatches.usable(w._writer)
        for stamp, batch in _mixed_messages(count):
            if batched:
                w.write_many(stamp, batch)
            else:
                for topic, raw in batch:
                    w.write(topic, stamp, raw)


def test_batched_mcap_writes_are_rosbags_own_bytes(tmp_path):
    """write_many gives rosbags' file and metadata byte for byte, across chunk boundaries."""
    # 25,000 batches: about 4.5 MiB, five chunks closed where rosbags closes them.
    _write_mixed(tmp_path / 'a' / 'out', 25_000, batched=True)
    _write_mixed(tmp_path / 'b' / 'out', 25_000, batched=False)
    for name in ('out.mcap', 'metadata.yaml'):
        assert (tmp_path / 'a' / 'out' / name).read_bytes() == \
            (tmp_path / 'b' / 'out' / name).read_bytes()
    from mcap.records import Chunk
    assert sum(isinstance(r, Chunk) for r in _mcap_records(tmp_path / 'a' / 'out' / 'out.mcap')) \
        >= 4


def test_write_many_falls_back_to_rosbags_when_its_writer_is_not_the_known_one(
        tmp_path, monkeypatch):
    """An unknown rosbags writer layout is written through rosbags itself, same bytes."""
    monkeypatch.setattr(bagio._McapBatches, 'usable', staticmethod(lambda writer: False))
    _write_mixed(tmp_path / 'a' / 'out', 300, batched=True)
    monkeypatch.undo()
    _write_mixed(tmp_path / 'b' / 'out', 300, batched=False)
    assert (tmp_path / 'a' / 'out' / 'out.mcap').read_bytes() == \
        (tmp_path / 'b' / 'out' / 'out.mcap').read_bytes()
