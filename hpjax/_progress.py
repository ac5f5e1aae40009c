"""A minimal progress bar for long host-side loops (studies, tracking), on stderr."""

from __future__ import annotations

import sys
import time


class Progress:
    """``with Progress(total, "sizing") as p: p.update(1)`` prints ``label  12/40  3.1 it/s``.

    Silent when ``enabled`` is False or stderr is not a terminal and ``force`` is False; then it
    prints one final line only, so logs stay readable.
    """

    def __init__(self, total: int, label: str = "", unit: str = "it", enabled: bool = True,
                 stream=None):
        self.total, self.label, self.unit = int(total), label, unit
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.n = 0
        self.t0 = time.perf_counter()
        self._last = 0.0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def rate(self) -> float:
        dt = time.perf_counter() - self.t0
        return self.n / dt if dt > 0 else 0.0

    def _line(self) -> str:
        return f"{self.label}  {self.n}/{self.total}  {self.rate:.2f} {self.unit}/s"

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.perf_counter()
        if self.enabled and self.tty and (now - self._last > 0.2 or self.n >= self.total):
            self._last = now
            self.stream.write("\r" + self._line())
            self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write(("\r" if self.tty else "") + self._line() + "\n")
            self.stream.flush()
            self.enabled = False
