"""Make a hang loud: a thread that notices when the process has stopped computing.

A wedged XLA:CPU thread pool (kdto/config.py) parks every thread on a futex: the process is alive,
uses no CPU and prints nothing, forever.  A long compile or solve, by contrast, keeps at least one
core busy.  So the watchdog samples the process's CPU time (all threads, `time.process_time`)
and declares a stall when it advanced by less than `min_cpu_s` (default 1 % of the window: a
process that shares a loaded machine still gets far more) over the last `stall_s` seconds of
wall time.  It then writes what the process was doing (the last `beat`), the Python stack of
every thread (`faulthandler`) and, where `gdb` is installed, the native stacks, and exits with
`EXIT_STALLED` instead of waiting forever.

On by default in the `kdto` command line (`--watchdog SECONDS`, `$KDTO_WATCHDOG_S`, 0 = off);
opt-in from Python as a context manager::

    with kdto.watchdog(stall_s=120):
        kdto.solve(...)
"""

from __future__ import annotations

import faulthandler
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time

__all__ = ["Watchdog", "watchdog", "beat", "EXIT_STALLED"]

EXIT_STALLED = 3
_current: Watchdog | None = None


class Watchdog:
    """Exit loudly when the process uses (almost) no CPU for `stall_s` seconds.

    `min_cpu_s`: CPU seconds below which a `stall_s` window counts as stalled.  `interval_s`:
    how often to sample.  `exit`: False only reports (stacks to `stream`) and keeps waiting,
    for callers that cannot lose their interpreter (notebooks).  `native`: also attach `gdb` for
    the C++ stacks of the parked threads."""

    def __init__(
        self,
        stall_s: float = 120.0,
        *,
        min_cpu_s: float | None = None,
        interval_s: float | None = None,
        exit: bool = True,
        native: bool = True,
        stream=None,
    ):
        if not stall_s > 0:
            raise ValueError(f"stall_s must be > 0, got {stall_s!r}")
        self.stall_s = float(stall_s)
        self.min_cpu_s = 0.01 * self.stall_s if min_cpu_s is None else float(min_cpu_s)
        self.interval_s = float(interval_s) if interval_s else max(0.05, min(5.0, stall_s / 12))
        self.exit = exit
        self.native = native
        self.stream = stream
        self.phase = "starting"
        self.stalls = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def beat(self, phase: str) -> None:
        """Record what the process is doing now (reported if it stalls)."""
        self.phase = phase

    def start(self) -> Watchdog:
        global _current
        self._thread = threading.Thread(target=self._run, name="kdto-watchdog", daemon=True)
        self._thread.start()
        _current = self
        return self

    def stop(self) -> None:
        global _current
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2 * self.interval_s + 1)
        if _current is self:
            _current = None

    def __enter__(self) -> Watchdog:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        # (wall, cpu) samples covering the last stall_s seconds.
        samples = [(time.monotonic(), time.process_time())]
        while not self._stop.wait(self.interval_s):
            now, cpu = time.monotonic(), time.process_time()
            samples.append((now, cpu))
            while len(samples) > 2 and now - samples[1][0] >= self.stall_s:
                samples.pop(0)
            t0, c0 = samples[0]
            if now - t0 >= self.stall_s and cpu - c0 < self.min_cpu_s:
                self._report(now - t0, cpu - c0)
                if self.exit:
                    try:  # the temp files of writes in flight (kdto/_io.py) go with the process
                        from kdto import _io

                        _io._remove_live_temps()
                    except Exception:  # loaded alone by path: no package, nothing to remove
                        pass
                    os._exit(EXIT_STALLED)
                samples = [(now, cpu)]

    def _report(self, wall: float, cpu: float) -> None:
        self.stalls += 1
        out = self.stream or sys.stderr
        try:
            out.write(
                f"\nkdto watchdog: no progress for {wall:.0f} s (the process used {cpu:.2f} s of "
                f"CPU) while {self.phase}.  Every thread is waiting: this is the XLA:CPU "
                "thread-pool wedge (kdto/config.py); stacks follow"
                + (f", then exit {EXIT_STALLED}.\n" if self.exit else ".\n")
            )
            out.flush()
            try:
                faulthandler.dump_traceback(file=out, all_threads=True)
            except (AttributeError, ValueError, OSError):  # a stream without a file descriptor
                import traceback

                for tid, frame in sys._current_frames().items():
                    out.write(f"Thread {tid}:\n{''.join(traceback.format_stack(frame))}")
            if self.native:
                out.write(native_stacks())
            out.flush()
        except Exception:  # reporting must never keep the process from exiting
            pass


def native_stacks(pid: int | None = None, timeout_s: float = 90.0) -> str:
    """The C++ stacks of every thread of `pid` (default: this process) from `gdb`, or a line
    saying why not.

    gdb stops every thread of the process it attaches to, this one's included, so its output
    goes to a file (a pipe that this process reads would fill and wedge both) and its time limit
    is kept by `timeout(1)`, a separate process that is not stopped."""
    gdb = shutil.which("gdb")
    if gdb is None:
        return "(native stacks: gdb not installed)\n"
    cmd = [gdb, "-p", str(pid or os.getpid()), "-batch", "-nx", "-ex", "thread apply all bt 30"]
    if shutil.which("timeout"):
        cmd = ["timeout", "-s", "KILL", str(int(timeout_s)), *cmd]
    try:
        with tempfile.TemporaryFile("w+") as f:
            subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            f.seek(0)
            text = f.read()
    except (OSError, subprocess.SubprocessError) as e:
        return f"(native stacks: gdb failed: {e})\n"
    lines = [ln for ln in text.splitlines() if ln.startswith(("Thread ", "#"))]
    return "native stacks (gdb):\n" + "\n".join(lines) + "\n"


def watchdog(stall_s: float = 120.0, **kw) -> Watchdog:
    """A `Watchdog` to use as a context manager (see the module docstring)."""
    return Watchdog(stall_s, **kw)


def beat(phase: str) -> None:
    """Tell the running watchdog, if any, what the process is doing now."""
    if _current is not None:
        _current.beat(phase)
