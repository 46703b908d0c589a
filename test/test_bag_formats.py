"""
Every bag format rosbag2 writes, read by hybrid_allocator_ros.bag.reader (issue 8).

Two kinds of data under test/data/formats/:

- ``corpus/``: bags written by test/rosbag2_corpus.py, one per format feature, each holding
  known messages (the generator's ``expected()``, computed from the message list, not from the
  files). Regenerated here and compared byte for byte with the committed files.
- bags written by rosbag2 itself: ros2/rosbag2's test resources (Apache-2.0), taken at test
  time from a git copy of ros2/rosbag2 (test/rosbag2_reference.py: commits and paths; never
  committed here; the tests that use them skip where there is none). Their metadata.yaml was
  written by rosbag2, so its counts are an independent account of what the storage holds, and
  its text is what yaml-cpp emits: the generator's layout is checked against it.
"""

import hashlib
import json
import os
from pathlib import Path
import shutil
import sqlite3
import sys

from hybrid_allocator_ros.bag import bagio
from hybrid_allocator_ros.bag.bagio import BagError
from hybrid_allocator_ros.bag.reader import open_input_bag
import pytest
from rosbags.rosbag2 import Reader
import yaml

sys.path.insert(0, str(Path(__file__).parent))
import rosbag2_corpus as corpus  # noqa: E402, I100
import rosbag2_reference  # noqa: E402, I100

FORMATS = Path(__file__).parent / 'data' / 'formats'
CORPUS = FORMATS / 'corpus'
ROSBAG2, ROSBAG2_MISSING = rosbag2_reference.materialise()
needs_rosbag2 = pytest.mark.skipif(ROSBAG2 is None, reason=str(ROSBAG2_MISSING))
BAGS = corpus.corpus()
BROKEN = {
    'broken_no_files': ['lists no storage file'],
    'broken_listed_twice': ['kilted_v9_sqlite3_0.db3', 'twice'],
    'broken_missing_file': ['rolling_v8_mcap_split_namespaced_1.mcap', 'does not exist'],
    'broken_count_mismatch': ['/wrench_cmd', 'metadata says 7', 'storage holds 6'],
    'broken_unknown_compression': ['lz4'],
    'broken_unlisted_topic': ['/thruster_faults', 'does not list', 'ros2 bag reindex'],
    'broken_no_metadata': ['no metadata.yaml', 'ros2 bag reindex'],
    'broken_file_count': ['rolling_v8_mcap_split_namespaced_0.mcap', 'metadata says 5',
                          'storage holds 4'],
    'broken_truncated_mcap': ['kilted_v9_mcap_0.mcap', 'damaged'],
}
# What rosbag2 itself wrote into these bags' metadata.yaml (message_count per topic).
ROSBAG2_BAGS = sorted(rosbag2_reference.SOURCES)


def read_all(path):
    """{topic: [(t, raw), ...]} of every message, in the order the reader yields them."""
    out = {}
    with open_input_bag(path) as bag:
        for topic, t, raw in bag.messages(list(bag.topics)):
            out.setdefault(topic, []).append((t, raw))
        return out, dict(bag.topics)


def snapshot(directory):
    """Every file under ``directory`` with its size, mtime and hash."""
    return {str(p.relative_to(directory)): (p.stat().st_size, p.stat().st_mtime_ns,
                                            hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(directory.rglob('*')) if p.is_file()}


# ----------------------------------------------------------------------------- the corpus

@pytest.mark.parametrize('name', sorted(BAGS))
def test_corpus_bag_yields_every_message_once(name):
    """Each message the generator wrote comes out once, with its bytes, in log-time order."""
    bag = BAGS[name]
    got, topics = read_all(CORPUS / name)
    expected = bag.expected()
    assert got == expected
    assert {n: (t.count, t.msgtype) for n, t in topics.items()} == {
        n: (len(v), next(m[1] for m in bag.messages if m[0] == n))
        for n, v in expected.items()}
    times = [t for msgs in got.values() for t, _ in msgs]
    assert len(times) == len(bag.messages)


@pytest.mark.parametrize('name', sorted(BAGS))
def test_corpus_wrenches_decode_to_the_known_tau(name):
    """The wrench bytes decode to (0.1 i, -0.05 i, 0.01 i), i the message's index in time."""
    got, _ = read_all(CORPUS / name)
    for topic, msgs in got.items():
        if not topic.endswith('/wrench_cmd'):
            continue
        for t, raw in msgs:
            i = round((t - corpus.START) / corpus.STEP)
            tau = bagio.wrench_tau(bagio.deserialize(raw, bagio.WRENCH))
            assert tau == pytest.approx((0.1 * i, -0.05 * i, 0.01 * i), abs=1e-12)


def test_corpus_regenerates_byte_identically(tmp_path):
    """The generator reproduces the committed corpus (sqlite's writer-version bytes masked)."""
    out = corpus.generate(tmp_path / 'corpus')
    committed = {str(p.relative_to(CORPUS)) for p in CORPUS.rglob('*') if p.is_file()}
    fresh = {str(p.relative_to(out)) for p in out.rglob('*') if p.is_file()}
    assert fresh == committed
    versions = json.loads((CORPUS / corpus.VERSIONS).read_text())
    same_libraries = versions == corpus.library_versions()
    differing = []
    for rel in sorted(committed - {corpus.VERSIONS}):
        a, b = (CORPUS / rel).read_bytes(), (out / rel).read_bytes()
        if rel.endswith('.db3') and len(a) == len(b) > 100:
            # Header bytes 92-99: "version-valid-for" and SQLITE_VERSION_NUMBER of the writer.
            a, b = a[:92] + a[100:], b[:92] + b[100:]
        if a != b:
            differing.append(rel)
    if differing and not same_libraries:
        pytest.skip(f'libzstd/sqlite differ from the corpus ({versions} vs '
                    f'{corpus.library_versions()}): {len(differing)} files differ in bytes')
    assert differing == []


@pytest.mark.parametrize('name', sorted(BROKEN))
def test_broken_bag_is_refused_naming_the_problem(name):
    """Each broken bag raises BagError whose message names what is wrong."""
    with pytest.raises(BagError) as info:
        read_all(CORPUS / name)
    for word in BROKEN[name]:
        assert word in str(info.value)


def test_broken_list_is_the_generators():
    """The broken bags tested here are the ones the generator writes (none untested)."""
    generated = {p.name for p in CORPUS.iterdir() if p.name.startswith('broken_')}
    assert generated == set(BROKEN)


def test_bare_storage_files_are_read():
    """A bare .db3 / .mcap (no metadata.yaml) is read in full: the storage lists its topics."""
    source = BAGS['kilted_v9_sqlite3'].expected()
    for path in (CORPUS / 'bare_db3' / 'recording.db3', CORPUS / 'bare_mcap' / 'recording.mcap'):
        got, _ = read_all(path)
        assert got == source
        with open_input_bag(path) as bag:
            assert bag.metadata_version is None
            assert bag.files == [path]


def test_bare_file_of_a_bag_or_of_a_split_set_is_refused(tmp_path):
    """One file of a bag, or of a split set without metadata, is refused (it is not all)."""
    with pytest.raises(BagError, match='pass the directory'):
        open_input_bag(CORPUS / 'kilted_v9_mcap' / 'kilted_v9_mcap_0.mcap')
    split = CORPUS / 'rolling_v8_mcap_split_namespaced'
    for f in split.glob('*.mcap'):
        shutil.copy(f, tmp_path / f.name)
    with pytest.raises(BagError, match='split bag') as info:
        open_input_bag(tmp_path / 'rolling_v8_mcap_split_namespaced_0.mcap')
    assert 'ros2 bag reindex' in str(info.value)
    with pytest.raises(BagError, match='no metadata.yaml'):
        open_input_bag(tmp_path)


def test_prefixed_paths_survive_a_renamed_bag(tmp_path):
    """Metadata < 4 prefix the bag's directory name: a renamed copy still reads in full."""
    for name in ('eloquent_v2_sqlite3', 'v3_sqlite3_file_zstd'):
        copy = tmp_path / f'renamed_{name}'
        shutil.copytree(CORPUS / name, copy)
        assert read_all(copy)[0] == BAGS[name].expected()


def test_wal_messages_are_read_from_a_private_copy():
    """The -wal holds 3 committed messages sqlite's immutable open (rosbags) never sees."""
    bag = CORPUS / 'jazzy_v9_sqlite3_wal'
    db = bag / 'jazzy_v9_sqlite3_wal_0.db3'
    wal = Path(f'{db}-wal')
    assert wal.stat().st_size > 0
    # sqlite itself, reading the main file alone, finds only the checkpointed part.
    immutable = sqlite3.connect(f'{db.resolve().as_uri()}?immutable=1', uri=True)
    assert immutable.execute('SELECT COUNT(*) FROM messages').fetchone() == (5,)
    immutable.close()
    before = snapshot(bag)
    got, topics = read_all(bag)
    assert sum(len(v) for v in got.values()) == 8
    assert got == BAGS['jazzy_v9_sqlite3_wal'].expected()
    assert snapshot(bag) == before          # no checkpoint, no -shm, nothing written


def test_reindexed_and_two_channel_bags_ignore_qos():
    """Lose nothing when QoS text differs between metadata and storage or between channels."""
    for name in ('jazzy_v9_sqlite3_reindexed', 'jazzy_v9_mcap_two_channels',
                 'jazzy_v9_sqlite3_two_publishers'):
        got, topics = read_all(CORPUS / name)
        assert got == BAGS[name].expected()
        assert topics['/wrench_cmd'].count == 6


def test_reading_never_modifies_the_users_files():
    """Every bag directory, good, broken or rosbag2's, is byte- and mtime-identical after."""
    theirs = sorted(ROSBAG2.iterdir()) if ROSBAG2 is not None else []
    for directory in sorted(CORPUS.iterdir()) + theirs:
        if not directory.is_dir():
            continue
        before = snapshot(directory)
        targets = [directory] + sorted(directory.glob('recording.*'))
        for target in targets:
            try:
                read_all(target)
            except BagError:
                pass
        assert snapshot(directory) == before, directory.name


# ---------------------------------------------------------------- bags rosbag2 itself wrote

@needs_rosbag2
@pytest.mark.parametrize('name', ROSBAG2_BAGS)
def test_rosbag2_bag_counts_match_rosbag2s_metadata(name):
    """Every message rosbag2 recorded comes out once; counts equal rosbag2's metadata.yaml."""
    directory = ROSBAG2 / name
    info = yaml.safe_load((directory / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    claimed = {e['topic_metadata']['name']: e['message_count']
               for e in info['topics_with_message_count']}
    got, topics = read_all(directory)
    assert {n: t.count for n, t in topics.items()} == claimed
    assert {n: len(v) for n, v in got.items()} == {n: c for n, c in claimed.items() if c}
    assert sum(claimed.values()) == info['message_count']
    merged = sorted(t for msgs in got.values() for t, _ in msgs)
    with open_input_bag(directory) as bag:
        assert [t for _, t, _ in bag.messages(list(bag.topics))] == merged


# rosbags (an independent reader) reads these in full; it drops every message of the talkers
# and of humble_convert_a (their storage QoS text differs from metadata.yaml's).
ROSBAGS_READS = ['foxy_cdr_test', 'galactic_file_compression', 'jazzy_service_events',
                 'jazzy_sqlite3_cdr_test']


@needs_rosbag2
@pytest.mark.parametrize('name', ROSBAGS_READS)
def test_rosbag2_bag_bytes_match_rosbags(name):
    """The same messages and bytes as rosbags' reader, where rosbags reads the bag in full."""
    got, _ = read_all(ROSBAG2 / name)
    with Reader(ROSBAG2 / name) as reader:
        ref = {}
        for connection, t, raw in reader.messages():
            ref.setdefault(connection.topic, []).append((t, bytes(raw)))
    assert {k: sorted(v) for k, v in got.items()} == {k: sorted(v) for k, v in ref.items()}


@needs_rosbag2
@pytest.mark.parametrize('name', ['humble_talker', 'iron_mcap_talker'])
def test_talker_bags_read_all_20_messages(name):
    """The issue's case: rosbags yields 0 of these bags' 20 messages (QoS text differs)."""
    with Reader(ROSBAG2 / name) as reader:
        assert sum(1 for _ in reader.messages()) == 0   # what replay_bag saw before issue 8
    got, _ = read_all(ROSBAG2 / name)
    assert {k: len(v) for k, v in got.items()} == {'/topic': 10, '/rosout': 10}


# ----------------------------------------------- the generator against rosbag2's own output

# (iron_mcap_talker's metadata.yaml was rewritten by PyYAML in rosbag2's repository.)
YAML_CPP_FILES = ['foxy_cdr_test', 'galactic_file_compression', 'humble_convert_a',
                  'humble_talker', 'jazzy_service_events', 'jazzy_sqlite3_cdr_test']


@needs_rosbag2
@pytest.mark.parametrize('name', YAML_CPP_FILES)
def test_emitter_reproduces_rosbag2s_metadata_text(name):
    """corpus.dump() of a rosbag2-written metadata.yaml gives that file's exact text."""
    text = (ROSBAG2 / name / 'metadata.yaml').read_text()
    assert corpus.dump(yaml.safe_load(text)) == text.rstrip('\n')


def _shape(node):
    if isinstance(node, dict):
        return [(k, _shape(v)) for k, v in node.items()]
    if isinstance(node, list):
        return [_shape(node[0])] if node and isinstance(node[0], dict) else []
    return None


@needs_rosbag2
@pytest.mark.parametrize('version, bag, real', [
    (4, 'foxy_v4_sqlite3', 'foxy_cdr_test'),
    (5, 'humble_v5_sqlite3', 'humble_convert_a'),
    (7, 'iron_v7_sqlite3_service_events', 'jazzy_sqlite3_cdr_test'),
    (8, 'rolling_v8_mcap_split_namespaced', 'jazzy_service_events'),
])
def test_metadata_fields_in_rosbag2s_order(version, bag, real):
    """Field names and order per version equal those of a metadata.yaml rosbag2 wrote."""
    ours = yaml.safe_load((CORPUS / bag / 'metadata.yaml').read_text())
    theirs = yaml.safe_load((ROSBAG2 / real / 'metadata.yaml').read_text())
    assert ours['rosbag2_bagfile_information']['version'] == version
    assert theirs['rosbag2_bagfile_information']['version'] == version
    assert _shape(ours) == _shape(theirs)


def _schema(path):
    db = sqlite3.connect(f'{path.resolve().as_uri()}?immutable=1', uri=True)
    try:
        return [r[0] for r in db.execute('SELECT sql FROM sqlite_master ORDER BY rowid')]
    finally:
        db.close()


# sqlite_storage.cpp, branch humble, SqliteStorage::initialize() (schema version 3): no
# rosbag2 test resource of that schema exists, so the text is copied from the source.
HUMBLE_SCHEMA_3 = [
    'CREATE TABLE schema(schema_version INTEGER PRIMARY KEY,ros_distro TEXT NOT NULL)',
    'CREATE TABLE metadata(id INTEGER PRIMARY KEY,metadata_version INTEGER NOT NULL,'
    'metadata TEXT NOT NULL)',
    'CREATE TABLE topics(id INTEGER PRIMARY KEY,name TEXT NOT NULL,type TEXT NOT NULL,'
    'serialization_format TEXT NOT NULL,offered_qos_profiles TEXT NOT NULL)',
    'CREATE TABLE messages(id INTEGER PRIMARY KEY,topic_id INTEGER NOT NULL,'
    'timestamp INTEGER NOT NULL, data BLOB NOT NULL)',
    'CREATE INDEX timestamp_idx ON messages (timestamp ASC)',
]


@needs_rosbag2
def test_sqlite_schemas_are_rosbag2s():
    """The tables of each schema equal those in a .db3 rosbag2 wrote (or its source text)."""
    assert _schema(CORPUS / 'foxy_v4_sqlite3' / 'foxy_v4_sqlite3_0.db3') == _schema(
        ROSBAG2 / 'foxy_cdr_test' / 'cdr_test_0.db3')
    assert _schema(CORPUS / 'kilted_v9_sqlite3' / 'kilted_v9_sqlite3_0.db3') == _schema(
        ROSBAG2 / 'jazzy_sqlite3_cdr_test' / 'cdr_test_0.db3')
    assert _schema(CORPUS / 'humble_v5_sqlite3' / 'humble_v5_sqlite3_0.db3') == HUMBLE_SCHEMA_3


def _mcap_layout(path):
    from hybrid_allocator_ros.bag import reader
    buf = path.read_bytes()
    ops = []
    for op, start, stop in reader._mcap_records(buf, 8, len(buf) - 8):
        if op == 0x06:
            chunk = reader._McapFile.__new__(reader._McapFile)
            chunk.path = path
            data = chunk._chunk_data(buf[start:stop], start)
            inner = [o for o, _s, _e in reader._mcap_records(data, 0, len(data))]
            op = ('chunk', tuple(sorted(set(inner))))
        if not ops or ops[-1] != op:
            ops.append(op)
    return ops


@needs_rosbag2
def test_mcap_record_layout_is_rosbag2s():
    """Record sequence of a Jazzy-era mcap equals that of rosbag2_storage_mcap's own file."""
    ours = _mcap_layout(CORPUS / 'rolling_v8_mcap_split_namespaced' /
                        'rolling_v8_mcap_split_namespaced_0.mcap')
    theirs = _mcap_layout(ROSBAG2 / 'jazzy_service_events' /
                          'bag_with_topics_and_service_events.mcap')
    assert ours == theirs


def test_damaged_mcap_chunk_is_refused(tmp_path):
    """A flipped byte inside a chunk with a CRC (as bagio writes them) is a BagError."""
    path = tmp_path / 'crc'
    raw = bagio.serialize(bagio.make_wrench(1.25, -2.5, 0.75), bagio.WRENCH)
    with bagio.AtomicBagWriter(path, 'mcap') as writer:
        writer.add_topic('/wrench_cmd', bagio.WRENCH)
        for i in range(5):
            writer.write('/wrench_cmd', corpus.START + i, raw)
    assert read_all(path)[1]['/wrench_cmd'].count == 5
    (file,) = path.glob('*.mcap')
    data = bytearray(file.read_bytes())
    at = data.index(raw) + len(raw) - 1
    data[at] ^= 0x40
    file.write_bytes(bytes(data))
    with pytest.raises(BagError, match='CRC'):
        read_all(path)


KEEPER = """
import sys
from hybrid_allocator_ros.bag.reader import open_input_bag
bags = [open_input_bag(path) for path in sys.argv[1:]]
print('open', flush=True)
sys.stdin.readline()
for bag in bags:
    bag.close()
"""


def test_copies_of_a_killed_reader_are_removed_by_the_next(tmp_path):
    """SIGKILL runs no clean-up; the next reader removes the copies of dead readers only."""
    import subprocess
    from hybrid_allocator_ros.bag import reader
    tmp = tmp_path / 'tmp'
    tmp.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp), PYTHONPATH=os.pathsep.join(sys.path))
    copied = [CORPUS / n for n in ('jazzy_v9_sqlite3_wal', 'galactic_v4_sqlite3_split_file_zstd',
                                   'jazzy_v9_mcap_file_zstd')]

    def keeper(bags):
        before = set(tmp.iterdir())
        proc = subprocess.Popen([sys.executable, '-c', KEEPER, *map(str, bags)], env=env,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline() == 'open\n'
        return proc, sorted(set(tmp.iterdir()) - before)

    killed, stale = keeper(copied)
    live, held = keeper(copied[:1])
    assert len(stale) == 3 and len(held) == 1
    assert all(p.name.startswith(f'{reader.PRIVATE_PREFIX}{killed.pid}-') for p in stale)
    # The decompressed mcap is unlinked once open: only its lock is left to find.
    mcap_dir = next(p for p in stale if not any(p.glob('*.db3')))
    assert [p.name for p in mcap_dir.iterdir()] == [reader.PRIVATE_LOCK]
    killed.kill()
    killed.wait()
    assert all(p.is_dir() for p in stale)        # what a SIGKILL leaves
    # The next process that opens a bag (one needing no copy) sweeps.
    subprocess.run([sys.executable, '-c', 'import sys\n'
                    'from hybrid_allocator_ros.bag.reader import open_input_bag\n'
                    'open_input_bag(sys.argv[1]).close()', str(CORPUS / 'humble_v5_mcap')],
                   env=env, check=True, timeout=60)
    assert not any(p.exists() for p in stale)
    assert held[0].is_dir() and any(held[0].glob('*.db3-wal'))   # a live reader's: untouched
    live.communicate('\n', timeout=60)
    assert live.returncode == 0 and list(tmp.iterdir()) == []


def test_a_sweep_leaves_what_is_not_a_dead_readers(tmp_path):
    from hybrid_allocator_ros.bag import reader
    dead = subprocess_pid_that_has_exited()
    keep = [tmp_path / 'other_dir', tmp_path / f'{reader.PRIVATE_PREFIX}{os.getpid()}-alive',
            tmp_path / f'.{reader.PRIVATE_PREFIX}{os.getpid()}-staging']
    gone = [tmp_path / f'.{reader.PRIVATE_PREFIX}{dead}-staging',
            tmp_path / f'{reader.PRIVATE_PREFIX}{dead}-removing']
    for p in keep + gone:
        p.mkdir()
    (tmp_path / f'{reader.PRIVATE_PREFIX}file').write_text('')
    assert sorted(reader.sweep_private_dirs(tmp_path)) == sorted(gone)
    assert all(p.is_dir() for p in keep)


def subprocess_pid_that_has_exited():
    import subprocess
    proc = subprocess.Popen([sys.executable, '-c', ''])
    proc.wait()
    return proc.pid
