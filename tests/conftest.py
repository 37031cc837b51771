import os
import signal
import tempfile
import zlib

import pytest

# robosuite and clifford import numba, which caches compiled code beside the package unless told
# otherwise; site-packages may be read-only.
os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(tempfile.gettempdir(), "hpga-numba-cache"))

# pytest-xdist workers share the machine's cores: each takes its share for torch, as do the
# CLIs it starts (the trainer's default threads are torch's default), instead of every worker
# running one thread per core
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    _share = max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))
    os.environ.setdefault("OMP_NUM_THREADS", str(_share))


@pytest.fixture(autouse=True)
def _sigint_untouched():
    """A test that leaves SIGINT ignored, re-handled or blocked breaks every later Ctrl-C test in
    its worker (an ignored or blocked SIGINT is inherited by every process it starts, too):
    restore it and fail that test. Native code can also set SIGINT's disposition behind Python's
    back (``getsignal`` then still names Python's handler), so each test starts by installing
    that handler again."""
    before = signal.getsignal(signal.SIGINT)
    if before is not None:
        signal.signal(signal.SIGINT, before)
    yield
    after = signal.getsignal(signal.SIGINT)
    blocked = signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, [])
    if blocked:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
    if after is not before:
        signal.signal(signal.SIGINT, before)
    if blocked or after is not before:
        pytest.fail(
            f"the test left SIGINT {'blocked' if blocked else 'unblocked'}, its handler "
            f"{before!r} -> {after!r}"
        )


@pytest.fixture(autouse=True)
def _seed_per_test(request):
    """Each test draws its random inputs from its own seed (a hash of its id): what it sees does
    not depend on which tests ran before it, and a failure reproduces when run alone."""
    import torch

    torch.manual_seed(zlib.crc32(request.node.nodeid.encode()))


@pytest.fixture(scope="module")
def envs():
    """``envs(task)``: one simulator per task for the module's tests (seed 0), built on first use
    (building one costs seconds; a test resets it)."""
    from hpga_fast.envs import make_env

    cache = {}

    def get(task):
        if task not in cache:
            cache[task] = make_env(task, 0)
        return cache[task]

    return get
