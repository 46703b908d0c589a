"""Process checks shared by the tests (not a test module)."""


def alive(pid):
    """Return whether process ``pid`` exists and is not a zombie (from /proc)."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except FileNotFoundError:
        return False
