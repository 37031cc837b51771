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

# A shell starts a background job (`cmd &` without job control) with SIGINT ignored, and Python
# then installs no KeyboardInterrupt handler; every process it starts inherits the ignored signal.
# The Ctrl-C tests need Ctrl-C to reach Python, however pytest was launched.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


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
