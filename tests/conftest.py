"""Strict test configuration.

x64 on, implicit rank promotion is an error, four CPU devices so sharding code is exercised, and
jaxtyping shape annotations checked at run time (beartype) for every hpjax module.

Compilation is most of the default run's time, so unless ``XLA_FLAGS`` is set the run uses
XLA:CPU's classic loop emitters and LLVM optimisation level 1 (compiles ≈ 40 % shorter, the same
arithmetic to rounding) and one thread per worker (the xdist workers already fill the cores):
``FAST_TEST_FLAGS``. ``XLA_FLAGS= pytest`` runs with XLA's defaults. The compiled programs are
kept between runs in ``.pytest_cache/jax-compilation`` (``TEST_CACHE``), so that a second run
mostly skips compilation.
"""

import functools
import os
import shutil
import tempfile

FAST_TEST_FLAGS = ("--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=1 "
                   "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
os.environ.setdefault("XLA_FLAGS", FAST_TEST_FLAGS)
# the hpjax command's persistent compilation cache in a folder of this run only (shared by the
# command's subprocesses and the xdist workers, which inherit the variable), never the user's
_OWN_CACHE = "HPJAX_CACHE_DIR" not in os.environ
os.environ.setdefault("HPJAX_CACHE_DIR", tempfile.mkdtemp(prefix="hpjax-test-cache-"))
os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_num_cpu_devices", 4)

from jaxtyping import install_import_hook  # noqa: E402

with install_import_hook("hpjax", "beartype.beartype"):
    import hpjax  # noqa: E402

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """../shared/data (real microscope images); tests using it skip when it is absent."""
    if not DATA_DIR.is_dir():
        pytest.skip(f"real-image folder {DATA_DIR} is absent")
    return DATA_DIR


@pytest.fixture(autouse=True)
def _no_persistent_cache_in_process(monkeypatch):
    """The ``hpjax`` command run in-process (``cli.main``) leaves JAX's persistent cache as
    the test run set it (``TEST_CACHE``, or off): JAX sets it up once per process, and the
    command's own cache would collect every later test's compilations; the command's
    subprocesses use this run's folder."""
    real = hpjax.enable_compilation_cache
    monkeypatch.setattr(hpjax, "enable_compilation_cache",
                        functools.wraps(real)(lambda path=None: None))


WORKER_GROUPS = {
    # files that compile the same estimator programs (snapshot sizes, batches, designs) run in
    # one worker, which then compiles each once
    "test_detect.py": "detection", "test_cli.py": "detection", "test_acceptance.py": "detection",
    "test_track.py": "tracking", "test_track_cli.py": "tracking",
}
"""Test files that share an xdist worker (``--dist loadgroup``); every other file is a group of
its own, so each file still runs in one worker and shares its compiled functions."""


TEST_CACHE = Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation"
"""JAX's persistent compilation cache of the test runs: shared by the xdist workers and kept
between runs in the checkout (git-ignored), for the programs that take ≥ 0.3 s to compile; a
later run loads them instead of compiling (compilation is most of a first run's time), a
fresh clone starts empty. ``HPJAX_TEST_CACHE=off`` runs without it."""

TEST_CACHE_LIMIT = 512 * 2**20
"""Bytes: a larger test cache (stale programs of older code) is emptied before a run."""


def pytest_configure(config):
    if os.environ.get("HPJAX_TEST_CACHE", "on").strip().lower() in ("", "0", "off", "no"):
        return
    if not hasattr(config, "workerinput") and TEST_CACHE.is_dir():  # before the workers start
        if sum(f.stat().st_size for f in TEST_CACHE.iterdir()) > TEST_CACHE_LIMIT:
            shutil.rmtree(TEST_CACHE, ignore_errors=True)
    TEST_CACHE.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(TEST_CACHE))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.3)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group(WORKER_GROUPS.get(name, name)))


def pytest_unconfigure(config):
    """Remove this run's compilation-cache folder (in the process that made it)."""
    if _OWN_CACHE and not hasattr(config, "workerinput"):
        shutil.rmtree(os.environ["HPJAX_CACHE_DIR"], ignore_errors=True)
