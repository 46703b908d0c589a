"""Keep every DDS participant the tests start on loopback, in a domain this run holds.

The rule: a participant of the tests (``rclpy.init`` in this process, or a child process given a
``ROS_DOMAIN_ID``) runs in a domain whose ``process.PrivateDomain`` lock this process holds, in
the machine's lock directory: the session's domain, or one held for a single test
(``private_domain`` fixture). Never domain 0. Two test runs at once on one machine therefore
never share a domain. The guard below refuses any other participant with an AssertionError.
"""

import os
import subprocess

from hybrid_allocator_ros import process
from hybrid_allocator_ros.process import (check_domain_id, held_domains, NoPrivateDomain,
                                          PrivateDomain, ros_environment)
import pytest

# Set before rclpy (or any child process) starts: Fast DDS must not send discovery beyond
# loopback, and parallel runs on one machine must not hear each other. A ROS_DOMAIN_ID given by
# the caller is used (checked by process's rule) but held like a private one, at once or not at
# all: a second run given the same domain fails instead of hearing the first. Without one the
# session holds a PrivateDomain. Domain 0, every vehicle's default, is never used: it counts as
# not given. The locks live as long as this process.
_GIVEN = os.environ.get('ROS_DOMAIN_ID', '').strip()
try:
    if _GIVEN not in ('', '0'):
        SESSION_DOMAIN = PrivateDomain(avoid='', wait=0.0,
                                       domains=[check_domain_id(_GIVEN)]).acquire()
    else:
        SESSION_DOMAIN = PrivateDomain().acquire()
except NoPrivateDomain as exc:
    raise pytest.UsageError(f'ROS_DOMAIN_ID={_GIVEN}: {exc}; unset ROS_DOMAIN_ID and the tests '
                            'hold a private domain of their own' if _GIVEN not in ('', '0')
                            else str(exc)) from exc
os.environ['ROS_DOMAIN_ID'] = str(SESSION_DOMAIN.domain_id)
os.environ.update(ros_environment())
os.environ.setdefault('MPLBACKEND', 'Agg')

#: Where this run's locks are: a test that points LOCK_DIR_ENV elsewhere holds nothing here.
LOCK_DIR = process.lock_dir_path()


def check_participant_domain(domain, what):
    """Raise AssertionError unless ``domain`` is held by this run in the machine's lock dir."""
    domain = check_domain_id(domain)
    held = held_domains(LOCK_DIR)
    if domain == 0 or domain not in held:
        raise AssertionError(
            f'{what} in DDS domain {domain}, which this test run does not hold (held: '
            f'{sorted(held)}): use the session domain or the private_domain fixture')


@pytest.fixture(autouse=True, scope='session')
def _participants_in_held_domains():
    """Guard ``rclpy.init`` and ``subprocess.Popen`` with check_participant_domain."""
    import rclpy
    init, popen_init = rclpy.init, subprocess.Popen.__init__

    def guarded_init(*args, domain_id=None, **kwargs):
        check_participant_domain(
            os.environ.get('ROS_DOMAIN_ID', '0') if domain_id is None else domain_id,
            'rclpy.init')
        return init(*args, domain_id=domain_id, **kwargs)

    def guarded_popen(self, *args, **kwargs):
        env = kwargs.get('env')
        if env is not None and 'ROS_DOMAIN_ID' in env:
            check_participant_domain(env['ROS_DOMAIN_ID'], 'a child process')
        popen_init(self, *args, **kwargs)

    rclpy.init, subprocess.Popen.__init__ = guarded_init, guarded_popen
    yield
    rclpy.init, subprocess.Popen.__init__ = init, popen_init


@pytest.fixture
def private_domain():
    """Return a DDS domain held for this test only (never the session's): for a second node."""
    with PrivateDomain() as dom:
        yield dom.domain_id
