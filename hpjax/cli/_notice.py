"""A one-line stderr notice while JAX compiles for more than a second (jax.monitoring)."""

from __future__ import annotations

import sys
import threading

_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
_DELAY = 1.0  # s of compilation before the notice


class CompileNotice:
    """Prints ``hpjax: compiling NAME (first call for this size) …`` on stderr when one XLA
    compilation has run for ``delay`` s; silent for quick compilations and cache hits."""

    def __init__(self, delay: float = _DELAY, stream=None):
        self.delay = delay
        self.stream = stream
        self._timers: dict[str, threading.Timer] = {}
        self._lock = threading.Lock()
        self.shown = 0

    def _say(self, name: str) -> None:
        import jax
        from tqdm import tqdm

        self.shown += 1
        later = ("the next run loads it from the compilation cache"
                 if jax.config.jax_compilation_cache_dir else "no compilation cache")
        tqdm.write(f"hpjax: compiling {name} (first call for this size; {later}) …",
                   file=self.stream or sys.stderr)

    def _start(self, event: str, value: float, **kwargs) -> None:
        if event != _BACKEND_COMPILE:
            return
        name = str(kwargs.get("fun_name", "a function"))
        timer = threading.Timer(self.delay, self._say, args=(name,))
        timer.daemon = True
        with self._lock:
            old = self._timers.pop(name, None)
            self._timers[name] = timer
        if old is not None:
            old.cancel()
        timer.start()

    def _stop(self, event: str, duration: float, **kwargs) -> None:
        if event != _BACKEND_COMPILE:
            return
        with self._lock:
            timer = self._timers.pop(str(kwargs.get("fun_name", "a function")), None)
        if timer is not None:
            timer.cancel()

    def install(self) -> CompileNotice:
        import jax.monitoring as monitoring

        monitoring.register_scalar_listener(self._start)
        monitoring.register_event_duration_secs_listener(self._stop)
        return self

    def remove(self) -> None:
        import jax.monitoring as monitoring

        monitoring.unregister_scalar_listener(self._start)
        monitoring.unregister_event_duration_listener(self._stop)
        with self._lock:
            timers, self._timers = list(self._timers.values()), {}
        for t in timers:
            t.cancel()
