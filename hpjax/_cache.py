"""JAX's persistent compilation cache in a per-user folder: compiled functions survive the process.

The first call of a jit-compiled function for a new size compiles it (seconds on a CPU); with the
cache on, a later process that makes the same call loads the compiled code from disk instead.
The ``hpjax`` command turns it on by default; library users call
:func:`enable_compilation_cache` once, before the first computation.

Folder: ``$HPJAX_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/hpjax``, else ``~/.cache/hpjax``.
``HPJAX_CACHE_DIR=off`` (or ``0``, ``none``, empty) disables it. A cache folder already set for
JAX (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is kept. The folder may be deleted at any
time; it only holds compiled code (typically tens of MB).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["compilation_cache_dir", "enable_compilation_cache"]

_OFF = ("", "0", "off", "none", "false", "no")


def compilation_cache_dir() -> Path | None:
    """The folder hpjax's compilation cache uses (module docstring), or None when disabled."""
    value = os.environ.get("HPJAX_CACHE_DIR")
    if value is not None:
        return None if value.strip().lower() in _OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "hpjax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache for this process; returns its folder.

    Parameters
    ----------
    path : the cache folder (created if missing); None: :func:`compilation_cache_dir`, which
        may say the cache is disabled (then nothing changes and None is returned).

    Every compilation is cached, however short (``jax_persistent_cache_min_compile_time_secs``
    = 0), since a pipeline such as ``detect`` compiles many small functions. Call it before the
    first jit-compiled computation: JAX reads the setting when it first compiles. A folder that
    cannot be created leaves the cache off (None) rather than failing.
    """
    import jax

    current = jax.config.jax_compilation_cache_dir
    if path is None and current:
        return Path(current)  # the user's own JAX setting wins
    folder = Path(path).expanduser() if path is not None else compilation_cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
