"""Process checks shared by the tests (not a test module)."""

import signal

#: What the tests send their children, each expecting exit 130 (process.signals_as_exceptions).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def default_signals():
    """``preexec_fn``: the child starts with every STOP_SIGNALS at its default action.

    A runner started under ``nohup`` passes SIGHUP ignored to its children, a shell's
    background job SIGINT, and a tool keeps an ignored signal ignored (as it should): a test
    that signals a child must start it with the defaults.
    """
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_DFL)


def alive(pid):
    """Return whether process ``pid`` exists and is not a zombie (from /proc)."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except FileNotFoundError:
        return False
