"""Progress where a person waits: a tqdm bar on a terminal, elsewhere (nohup, Slurm, CI logs) one plain line every
`every` seconds, so a log file shows a long job alive without a bar's carriage returns filling it."""

from __future__ import annotations

import os
import sys
import time
from typing import TextIO

from tqdm import tqdm

DEFAULT_EVERY = 30.0  # seconds between two lines off a terminal; ESNET_PROGRESS_EVERY overrides it


def default_every() -> float:
    try:
        return float(os.environ.get("ESNET_PROGRESS_EVERY", DEFAULT_EVERY))
    except ValueError:
        return DEFAULT_EVERY


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    h, m = divmod(s, 3600)
    m, s = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


class Progress:
    """`with Progress(total, desc) as p: ... p.update(); p.set_postfix(loss=0.4)`.

    On a terminal: a tqdm bar. Off one: `desc: 1200/4000 (30 %), 6.7 it/s, loss 0.412, ETA 7m00s` every `every`
    seconds, and once at the end of a job that lasted that long. `enabled=False` prints nothing.
    """

    def __init__(
        self,
        total: int,
        desc: str,
        *,
        initial: int = 0,
        enabled: bool = True,
        every: float | None = None,
        unit: str = "it",
        stream: TextIO | None = None,
    ) -> None:
        self.total, self.desc, self.n, self.unit = int(total), desc, int(initial), unit
        self.stream = stream if stream is not None else sys.stderr
        self.every = default_every() if every is None else float(every)
        self.postfix: dict[str, object] = {}
        tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True, file=self.stream,
                         disable=not tty)  # fmt: skip
        self._lines = enabled and not tty
        self._start = self._last = time.perf_counter()
        self._start_n = self.n

    def update(self, n: int = 1) -> None:
        self.n += n
        self._bar.update(n)
        if self._lines and time.perf_counter() - self._last >= self.every:
            self._line()

    def set_postfix(self, **values) -> None:
        self.postfix = values
        self._bar.set_postfix(**values)

    def line(self) -> str:
        elapsed = max(time.perf_counter() - self._start, 1e-9)
        rate = (self.n - self._start_n) / elapsed
        share = f" ({100 * self.n / self.total:.0f} %)" if self.total else ""
        parts = [f"{self.desc}: {self.n}/{self.total}{share}"]
        parts.append(f"{rate:.2f} {self.unit}/s")
        parts += [f"{k} {v}" for k, v in self.postfix.items()]
        if rate > 0 and self.n < self.total:
            parts.append(f"ETA {_duration((self.total - self.n) / rate)}")
        elif self.n >= self.total:
            parts.append(f"done in {_duration(elapsed)}")
        return ", ".join(parts)

    def _line(self) -> None:
        self._last = time.perf_counter()
        print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        self._bar.close()
        # A closing line only for a job long enough to have been due one: short jobs (a quick data check before a
        # one-line error) stay silent.
        if self._lines and self.n > self._start_n and time.perf_counter() - self._start >= self.every:
            self._line()
        self._lines = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
