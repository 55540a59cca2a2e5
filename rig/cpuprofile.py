"""Where a rig process spends its CPU: a sampling profiler on the process's own CPU time.

``$RIG_CPU_PROFILE=DIR`` makes every node and broker the supervisor starts sample its Python stack
as it uses CPU (``ITIMER_PROF``: the user and system time of the whole process; the kernel checks
it at each scheduler tick, so a sample comes at most once a millisecond and at least once per
tick of CPU used; a process that sleeps or waits for a CPU takes none, unlike a wall-clock
profiler, whose samples on a busy machine are mostly the time a woken process waited to run)
and write ``DIR/NAME.folded`` when it stops: one line per distinct stack,
``outer;...;inner COUNT``, as flamegraph.pl, speedscope and inferno read it (``rig cpuprofile
DIR`` prints the tables). A sample taken in a system call is charged to the line that made it.

Each frame is ``function (file:line)`` with the file relative to the package; SIGPROF is handled in
the main thread, so the CPU of another thread is charged to the main thread's stack at that
moment (the rig's processes do their work in their main thread). The handler costs a few
microseconds per sample, about 0.5 % of the CPU it measures.
"""

from __future__ import annotations

import os
import signal
import sys
from collections import Counter
from pathlib import Path
from types import FrameType

#: The environment variable naming the directory the profiles go to.
ENV = "RIG_CPU_PROFILE"
#: Seconds of the process's CPU time between samples.
INTERVAL_S = 1e-3
_ROOT = str(Path(__file__).resolve().parent.parent) + os.sep


def _where(code_file: str) -> str:
    if code_file.startswith(_ROOT):
        return code_file[len(_ROOT):]
    i = code_file.find("site-packages" + os.sep)
    return code_file[i + 14:] if i >= 0 else os.path.basename(code_file)


class CpuSampler:
    """Count the Python stacks the process is in, once per ``interval_s`` of its CPU time."""

    def __init__(self, interval_s: float = INTERVAL_S) -> None:
        self.interval_s = interval_s
        self.stacks: Counter[tuple[str, ...]] = Counter()
        self._names: dict[tuple[object, int], str] = {}
        self._old: object = None
        self.running = False

    def _on_prof(self, signum: int, frame: FrameType | None) -> None:
        out = []
        names = self._names
        while frame is not None:
            code = frame.f_code
            key = (code, frame.f_lineno)
            name = names.get(key)
            if name is None:
                name = names[key] = f"{code.co_qualname} ({_where(code.co_filename)}:{frame.f_lineno})"
            out.append(name)
            frame = frame.f_back
        out.reverse()
        self.stacks[tuple(out)] += 1

    def start(self) -> CpuSampler:
        self._old = signal.signal(signal.SIGPROF, self._on_prof)
        signal.setitimer(signal.ITIMER_PROF, self.interval_s, self.interval_s)
        self.running = True
        return self

    def stop(self) -> None:
        if not self.running:
            return
        signal.setitimer(signal.ITIMER_PROF, 0, 0)
        signal.signal(signal.SIGPROF, self._old if self._old is not None else signal.SIG_DFL)
        self.running = False

    def folded(self) -> str:
        """The samples as folded stacks (``a;b;c COUNT`` per line, most samples first)."""
        return "".join(f"{';'.join(s)} {n}\n" for s, n in self.stacks.most_common())

    def write(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(self.folded())
        os.replace(tmp, path)


def from_env() -> CpuSampler | None:
    """A started sampler when ``$RIG_CPU_PROFILE`` is set (else None); write it with :func:`finish`."""
    if not os.environ.get(ENV):
        return None
    return CpuSampler().start()


def finish(sampler: CpuSampler | None, name: str) -> None:
    """Stop ``sampler`` and write ``$RIG_CPU_PROFILE/NAME.folded`` (a failure is said, not raised)."""
    if sampler is None:
        return
    sampler.stop()
    try:
        sampler.write(Path(os.environ[ENV]) / f"{name}.folded")
    except (OSError, KeyError) as exc:
        print(f"warning: {name}: cannot write its CPU profile: {exc}", file=sys.stderr)


def read_folded(path: Path) -> Counter[tuple[str, ...]]:
    """The stacks of a ``.folded`` file (lines that do not parse are skipped)."""
    out: Counter[tuple[str, ...]] = Counter()
    for line in path.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if stack and n.isdigit():
            out[tuple(stack.split(";"))] += int(n)
    return out


def _function(frame: str) -> str:
    """``f (file:line)`` -> ``f (file)``."""
    head, sep, where = frame.rpartition(" (")
    return f"{head} ({where.rpartition(':')[0]})" if sep and ":" in where else frame


def tables(stacks: Counter[tuple[str, ...]], top: int = 25) -> tuple[int, list[tuple[str, int]], list[tuple[str, int]]]:
    """(samples, the ``top`` frames by self samples, the ``top`` functions by inclusive samples,
    leaving out those in every sample: the entry points)."""
    total = sum(stacks.values())
    own: Counter[str] = Counter()
    incl: Counter[str] = Counter()
    for s, n in stacks.items():
        own[s[-1]] += n
        for f in {_function(f) for f in s}:
            incl[f] += n
    return total, own.most_common(top), [(f, n) for f, n in incl.most_common() if n < total][:top]


def render(name: str, stacks: Counter[tuple[str, ...]], top: int = 25) -> str:
    """The tables of :func:`tables` as text, in % of the process's samples."""
    total, own, incl = tables(stacks, top)
    lines = [f"{name}: {total} samples"]
    if not total:
        return lines[0]
    lines.append("  self   line")
    lines += [f"  {100 * n / total:5.1f}% {f}" for f, n in own]
    lines.append("  incl   function")
    lines += [f"  {100 * n / total:5.1f}% {f}" for f, n in incl]
    return "\n".join(lines)
