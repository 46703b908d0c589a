"""Start and stop ROS 2 node processes without ros2 launch; the one home of the DDS domain rule.

``ros2 launch`` is the usual way to start several nodes; the bag replay tool, the simulation
trials and the tests need the same thing from plain Python (and where launch is not installed).
Every process started here gets a loopback-only DDS environment (``ros_environment``) in a domain
checked by ``check_domain_id``; tools that start their own nodes hold a ``PrivateDomain``, a
domain no concurrent run on this machine holds and never the user's ``$ROS_DOMAIN_ID``.
"""

import contextlib
import ctypes
import errno
import fcntl
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

#: The domain ids Fast DDS can map to ports on Linux with its default port parameters: the
#: metatraffic unicast port of participant 0 in domain d is 7400 + 250 d + 10, below the
#: ephemeral range (32768); 101 is the last domain that fits (rcl reads -1 as "default" = 0).
DOMAIN_IDS = range(0, 102)

#: Domains the tools pick from when none is given: above the small numbers vehicles use.
PRIVATE_DOMAINS = range(60, 102)

#: Where the per-domain lock files live (shared by every user: the domain space is machine-wide).
LOCK_DIR_ENV = 'HYBRID_ALLOCATOR_LOCK_DIR'

# (lock directory, domain) of every PrivateDomain lock this process holds now.
_HELD = set()


def check_domain_id(value):
    """Return ``value`` as a ROS_DOMAIN_ID int in 0..101, else raise ValueError saying why.

    Accepts an int or a decimal string (a command-line or environment value). -1 is refused:
    rcl reads it as "the default", that is domain 0, the domain the tools promise never to use
    on their own; beyond 101 Fast DDS aborts (its ports overrun the ephemeral range).
    """
    if isinstance(value, bool):
        raise ValueError(f'domain id {value!r} is not an integer')
    if isinstance(value, str):
        text = value.strip()
        try:
            value = int(text, 10)
        except ValueError:
            raise ValueError(f'domain id {text!r} is not an integer') from None
    elif not isinstance(value, int):
        raise ValueError(f'domain id {value!r} is not an integer')
    if value not in DOMAIN_IDS:
        hint = (' (rcl reads -1 as its default, domain 0)' if value == -1 else
                ' (Fast DDS cannot map larger ids to ports)' if value > DOMAIN_IDS[-1] else '')
        raise ValueError(f'domain id {value} is outside {DOMAIN_IDS[0]}..{DOMAIN_IDS[-1]}{hint}')
    return value


def domain_id_argument(text):
    """``argparse`` type for ``--domain-id``: check_domain_id, reported as a usage error."""
    import argparse
    try:
        return check_domain_id(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def ros_environment(domain_id=None, base=None):
    """Return an environment for a DDS participant that stays on this machine.

    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` keeps Fast DDS discovery on loopback. The domain
    is ``domain_id`` (checked), else ``base``'s ``ROS_DOMAIN_ID`` (checked), else ValueError:
    without one rcl would use domain 0. ``base`` defaults to ``os.environ``, which is not changed.
    """
    env = dict(os.environ if base is None else base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if domain_id is None:
        if 'ROS_DOMAIN_ID' not in env:
            raise ValueError('no DDS domain: pass a domain id or set ROS_DOMAIN_ID '
                             '(tools that start their own nodes use a PrivateDomain)')
        domain_id = env['ROS_DOMAIN_ID']
    env['ROS_DOMAIN_ID'] = str(check_domain_id(domain_id))
    # A venv holding the ros-jazzy-* wheels is itself an ament prefix.
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def lock_dir_path():
    """Return the directory of the per-domain lock files (``$HYBRID_ALLOCATOR_LOCK_DIR``)."""
    return os.environ.get(LOCK_DIR_ENV) or os.path.join(
        tempfile.gettempdir(), 'hybrid_allocator_ros-domains')


def _lock_dir():
    path = lock_dir_path()
    try:
        os.mkdir(path)
        # Sticky and world-writable like /tmp: every user's runs share one set of locks.
        os.chmod(path, 0o1777)
    except FileExistsError:
        pass
    return path


def held_domains(directory=None):
    """Return the domains this process holds a ``PrivateDomain`` lock on in ``directory``.

    ``directory`` defaults to ``lock_dir_path()``: a lock in another directory keeps no
    concurrent run out of the domain.
    """
    directory = lock_dir_path() if directory is None else directory
    return frozenset(d for where, d in _HELD if where == directory)


def _candidates(avoid, domains=PRIVATE_DOMAINS):
    """Return ``domains`` in the order this process tries them (never ``avoid``)."""
    avoid = str(avoid).strip() if avoid is not None else None
    choices = [d for d in domains if str(d) != avoid]
    # Start at a pid-dependent place so concurrent runs rarely contend for the same lock.
    start = os.getpid() % len(choices)
    return choices[start:] + choices[:start]


def participant_port(domain_id, participant=0):
    """Return the RTPS metatraffic unicast port of a participant: 7400 + 250 d + 10 + 2 p."""
    return 7400 + 250 * domain_id + 10 + 2 * participant


def domain_in_use(domain_id):
    """Return True if a DDS participant (of any program) is in ``domain_id`` on this machine.

    The first participant of a domain binds its metatraffic unicast port (``participant_port``)
    without SO_REUSEADDR; if this process cannot bind it, someone is there.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(('0.0.0.0', participant_port(domain_id)))
    except OSError as exc:
        return exc.errno == errno.EADDRINUSE
    finally:
        sock.close()
    return False


class NoPrivateDomain(RuntimeError):
    """Every private domain is held by another run on this machine."""


class PrivateDomain:
    """A DDS domain that no concurrent run on this machine holds, as a context manager.

    ``with PrivateDomain() as dom: ... dom.domain_id``. The domain is one of PRIVATE_DOMAINS,
    never ``avoid`` (default: ``$ROS_DOMAIN_ID``, the user's own domain). It is held by an
    exclusive ``flock`` on ``<lock dir>/domain-<id>.lock``; the kernel drops the lock when the
    holder exits however it exits (SIGKILL included), so a stale lock cannot exist. The lock fd is
    close-on-exec: children (the node) use the domain but do not hold it. With ``probe`` (the
    default) a domain in which some participant already runs (a program that does not take
    these locks: ``domain_in_use``) is skipped too. If every domain is taken, waits up to
    ``wait`` seconds, then raises NoPrivateDomain. ``domains`` narrows the choice (checked ids;
    ``domains=[d], avoid=''`` holds exactly the domain ``d`` that a caller chose).
    """

    def __init__(self, avoid=None, wait=30.0, probe=True, domains=PRIVATE_DOMAINS):
        self.avoid = os.environ.get('ROS_DOMAIN_ID') if avoid is None else avoid
        self.wait = wait
        self.probe = probe
        self.domains = [check_domain_id(d) for d in domains]
        self.domain_id = None
        self._fd = None
        self._where = None

    def acquire(self):
        """Take the lock of a free private domain; return self."""
        directory = _lock_dir()
        deadline = time.monotonic() + self.wait
        while True:
            for domain in _candidates(self.avoid, self.domains):
                path = os.path.join(directory, f'domain-{domain}.lock')
                fd = os.open(path, os.O_RDONLY | os.O_CREAT | os.O_CLOEXEC, 0o644)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError as exc:
                    os.close(fd)
                    if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                        raise
                    continue
                if self.probe and domain_in_use(domain):
                    os.close(fd)
                    continue
                self._fd, self.domain_id, self._where = fd, domain, (directory, domain)
                _HELD.add(self._where)
                return self
            if time.monotonic() >= deadline:
                if self.domains != list(PRIVATE_DOMAINS):
                    raise NoPrivateDomain(
                        f'DDS domain(s) {self.domains} held by another run or in use on this '
                        f'machine (locks in {directory})')
                raise NoPrivateDomain(
                    f'all {len(PRIVATE_DOMAINS)} private DDS domains '
                    f'({PRIVATE_DOMAINS[0]}..{PRIVATE_DOMAINS[-1]}) are held by other runs or '
                    f'in use on this machine (locks in {directory}); pass --domain-id')
            time.sleep(0.2)

    def release(self):
        """Give the domain back (idempotent)."""
        if self._fd is not None:
            os.close(self._fd)   # closing the only fd drops the flock
            self._fd = None
            _HELD.discard(self._where)

    def environment(self, base=None):
        """Return ``ros_environment`` for this domain."""
        return ros_environment(self.domain_id, base)

    def __enter__(self):
        """Acquire on entry."""
        return self.acquire()

    def __exit__(self, *exc):
        """Release on exit."""
        self.release()
        return False


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP arrived: unwinds like Ctrl-C (finally-blocks run, exit status 130).

    A KeyboardInterrupt subclass (so a BaseException, not caught by ``except Exception``), so
    every handler that cleans up after Ctrl-C cleans up after a termination signal too.
    """

    def __init__(self, signum):
        self.signum = signum
        super().__init__(f'terminated by {signal.Signals(signum).name}')


def interrupted(exc):
    """Return whether ``exc`` is, or was raised because of, Ctrl-C or a termination signal.

    A KeyboardInterrupt (or Terminated) raised in Python code that a C extension called
    reaches the caller as another exception chained from it: rclpy builds a message it
    deserializes in Python, and pybind11 re-raises what happens there as a TypeError ('Unable
    to convert function return value'). Such an exception is the interrupt, not a failure:
    every tool's main treats it as one (exit 130, nodes stopped, no traceback).
    """
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ if exc.__cause__ is not None else exc.__context__
    return False


@contextlib.contextmanager
def signals_as_exceptions(signals=(signal.SIGTERM, signal.SIGHUP)):
    """Within the block, the given signals raise Terminated in the main thread.

    The default action of SIGTERM and SIGHUP ends the process at once: no finally-block runs, so
    partial output, logs and child nodes would be left behind. A signal the process was told
    to ignore (``nohup`` ignores SIGHUP) stays ignored. Outside the main thread (where Python
    cannot install handlers) this is a no-op. The previous handlers are restored after.
    """
    def handler(signum, _frame):
        raise Terminated(signum)

    previous = {}
    try:
        for sig in signals:
            if signal.getsignal(sig) == signal.SIG_IGN:
                continue
            try:
                previous[sig] = signal.signal(sig, handler)
            except ValueError:   # not the main thread
                break
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def die_with_parent():
    """``preexec_fn`` for Popen: the child gets SIGTERM when its parent dies (Linux).

    Runs in the child before exec; however the parent dies (SIGKILL included), a node never
    outlives the tool or test that started it. The signal follows the parent *thread* that
    started the child: start children from the main thread.
    """
    try:
        libc = ctypes.CDLL('libc.so.6', use_errno=True)
        libc.prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except OSError:
        pass


def find_executable(name):
    """Return the path of console script ``name``: beside this Python or script, PATH, lib/.

    Raises FileNotFoundError naming the places looked in.
    """
    candidates = [os.path.join(os.path.dirname(sys.executable), name)]
    if sys.argv and sys.argv[0]:
        # Beside the running console script (colcon and the venv put them in lib/PACKAGE/).
        candidates.append(os.path.join(os.path.dirname(os.path.abspath(sys.argv[0])), name))
    on_path = shutil.which(name)
    if on_path:
        candidates.append(on_path)
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            candidates.append(os.path.join(prefix, 'lib', 'hybrid_allocator_ros', name))
    for path in candidates:
        if os.path.isfile(path) and os.access(path, os.X_OK):
            return path
    raise FileNotFoundError(
        f'executable {name!r} not found (looked in {candidates}); '
        'install the package (make setup, or colcon build and source install/setup.bash)')


class NodeProcess:
    """One node process: ``NodeProcess('hybrid_allocator', ros_args=[...])`` as a context manager.

    ``stop()`` sends SIGINT (what Ctrl-C and ros2 launch send), then SIGTERM, then SIGKILL. On
    Linux the child also gets SIGTERM when its parent dies by any signal, so a node never
    outlives its owner. Start it from the main thread (the death signal follows the thread that
    started it). Output goes to ``log_path`` if given, else is inherited.
    """

    def __init__(self, executable, args=(), ros_args=(), env=None, log_path=None):
        self.executable = executable
        self.args = list(args)
        self.ros_args = list(ros_args)
        self.env = ros_environment() if env is None else env
        self.log_path = log_path
        self.proc = None
        self._log = None

    @property
    def command(self):
        """Return the argv the process is started with."""
        path = (self.executable if os.path.sep in self.executable
                else find_executable(self.executable))
        argv = [path] + self.args
        if self.ros_args:
            argv += ['--ros-args'] + self.ros_args
        return argv

    def start(self):
        """Start the process (in a new session, so a terminal's Ctrl-C reaches only the owner)."""
        if self.log_path is not None:
            self._log = open(self.log_path, 'wb')
        self.proc = subprocess.Popen(
            self.command, env=self.env, stdin=subprocess.DEVNULL,
            stdout=self._log, stderr=subprocess.STDOUT if self._log else None,
            start_new_session=True,
            preexec_fn=die_with_parent if sys.platform.startswith('linux') else None)
        return self

    def running(self):
        """Return True while the process is alive."""
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout=5.0):
        """Stop the process and return its exit code (never leaves an orphan)."""
        if self.proc is None:
            return None
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and self.proc.poll() is None:
                time.sleep(0.02)
        code = self.proc.wait()
        if self._log is not None:
            self._log.close()
            self._log = None
        return code

    def __enter__(self):
        """Start on entry."""
        return self.start()

    def __exit__(self, *exc):
        """Stop on exit, whatever happened."""
        self.stop()
        return False
