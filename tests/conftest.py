import os
import tempfile

# robosuite and clifford import numba, which caches compiled code beside the package unless told
# otherwise; site-packages may be read-only.
os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(tempfile.gettempdir(), "hpga-numba-cache"))
