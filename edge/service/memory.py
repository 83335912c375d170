"""The process's memory: measured (/proc, glibc ``mallinfo2``) and kept flat (glibc ``mallopt``, ``malloc_trim``).

Why: the daemon's threads allocate and free large numpy temporaries (a block of
samples, a segment's FFT) all day. glibc's malloc, left to its defaults, gives
each thread an arena of its own (up to 8 per core), and raises its mmap threshold
each time a large block is freed, so that later blocks of that size are carved
from the arenas instead of being mapped and unmapped; freed memory then stays in
the arenas in fragments, and the resident set creeps up over hours. The daemon
therefore fixes the malloc tunables at start (`tune_malloc`) and hands free
memory back to the system from its storage loop (`trim`).

Every call here fails soft: on a system without glibc (musl, macOS) the functions
return None / False and change nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import functools

# glibc <malloc.h> mallopt parameters
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8


class _Mallinfo2(ctypes.Structure):
    # glibc >= 2.33 <malloc.h> struct mallinfo2 (all size_t)
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
        "keepcost")]


@functools.lru_cache(maxsize=1)
def _libc():
    """The C library if it is glibc (has mallopt and malloc_trim), else None."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.mallopt.restype = ctypes.c_int
        libc.malloc_trim.argtypes = [ctypes.c_size_t]
        libc.malloc_trim.restype = ctypes.c_int
    except (OSError, AttributeError):
        return None
    return libc


@dataclasses.dataclass(frozen=True)
class MallocTuning:
    """glibc malloc tunables the daemon sets at start.

    Attributes
    ----------
    arena_max : int
        At most this many malloc arenas (glibc default: 8 per core). Few arenas
        means the threads' freed memory is reused by the next allocation instead of
        sitting in an arena of its own.
    mmap_threshold_bytes : int
        Allocations of at least this size are mmapped and unmapped when freed
        (given back at once). Setting it also switches off glibc's dynamic
        threshold, which otherwise climbs to 32 MiB after the first large free.
    trim_threshold_bytes : int
        Free memory at the top of the main heap beyond this is given back at once.
    """

    arena_max: int = 2
    mmap_threshold_bytes: int = 64 * 1024
    trim_threshold_bytes: int = 128 * 1024


def tune_malloc(tuning: MallocTuning = MallocTuning()) -> bool:
    """Set `tuning` with ``mallopt``; True if glibc accepted all of it.

    An environment setting (MALLOC_ARENA_MAX, MALLOC_MMAP_THRESHOLD_, ...) is
    overridden: the daemon's memory must not depend on how it was started. Must be
    called before the daemon's threads start (arena_max holds for arenas created
    after the call).
    """
    libc = _libc()
    if libc is None:
        return False
    ok = True
    for param, value in ((M_ARENA_MAX, tuning.arena_max), (M_MMAP_THRESHOLD, tuning.mmap_threshold_bytes),
                         (M_TRIM_THRESHOLD, tuning.trim_threshold_bytes)):
        try:
            ok = bool(libc.mallopt(param, int(value))) and ok
        except (OSError, ctypes.ArgumentError):
            ok = False
    return ok


def trim() -> bool:
    """``malloc_trim(0)``: give the free pages of every arena back to the system.

    Returns True if memory was released, False if none was or there is no glibc.
    """
    libc = _libc()
    if libc is None:
        return False
    try:
        return bool(libc.malloc_trim(0))
    except OSError:
        return False


@dataclasses.dataclass(frozen=True)
class MallocInfo:
    """glibc malloc's accounting over all arenas, bytes (``mallinfo2``).

    Attributes
    ----------
    in_use_bytes : int
        Allocated and not freed (arenas and mmapped chunks).
    free_bytes : int
        Freed but held by the arenas (fragments; what `trim` may give back).
    mmapped_bytes : int
        In chunks mmapped on their own.
    arena_bytes : int
        Obtained from the system for the arenas (sbrk and arena heaps).
    """

    in_use_bytes: int
    free_bytes: int
    mmapped_bytes: int
    arena_bytes: int


def mallinfo() -> MallocInfo | None:
    """glibc's ``mallinfo2()`` (glibc >= 2.33), or None where it does not exist."""
    libc = _libc()
    if libc is None or not hasattr(libc, "mallinfo2"):
        return None
    try:
        fn = libc.mallinfo2
        fn.argtypes = []
        fn.restype = _Mallinfo2
        m = fn()
    except (OSError, AttributeError):
        return None
    return MallocInfo(in_use_bytes=int(m.uordblks + m.hblkhd), free_bytes=int(m.fordblks),
                      mmapped_bytes=int(m.hblkhd), arena_bytes=int(m.arena))


def process_memory() -> dict[str, int | None]:
    """This process's memory, bytes: the resident set and its anonymous, file-backed and
    shared parts (/proc/self/status), and malloc's in-use and free-but-held totals
    (`mallinfo`). A value the system does not give is None."""
    out: dict[str, int | None] = {k: None for k in (
        "rss_bytes", "rss_anon_bytes", "rss_file_bytes", "rss_shmem_bytes",
        "malloc_in_use_bytes", "malloc_free_bytes", "malloc_mmapped_bytes")}
    keys = {"VmRSS": "rss_bytes", "RssAnon": "rss_anon_bytes", "RssFile": "rss_file_bytes",
            "RssShmem": "rss_shmem_bytes"}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                k = keys.get(line.split(":", 1)[0])
                if k:
                    out[k] = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    info = mallinfo()
    if info is not None:
        out["malloc_in_use_bytes"] = info.in_use_bytes
        out["malloc_free_bytes"] = info.free_bytes
        out["malloc_mmapped_bytes"] = info.mmapped_bytes
    return out


def prefault(obj: object, max_depth: int = 6) -> int:
    """Make every page of the numpy arrays reachable from `obj` resident now; the bytes of
    the arrays made so.

    Why: ``np.zeros`` takes large buffers from ``calloc`` (mmap), whose pages the kernel
    maps only when first written. A buffer sized for the worst case — the derivation's
    sample buffer holds a segment at the slowest speed (`SectionDeriver`: 4 x 202 786
    samples at 10 kHz, twice, 18 MiB with the others at the reference load) — then becomes
    resident only as the run first reaches into it: the RSS creeps up, ever more slowly,
    for as long as new high-water marks come (issue 16: the memory test's window measured
    +2.16 MB before the daemon prefaulted, +0.50 MB after). Touched when built, the memory
    is taken once, at start, and a later growth of the RSS is a real one
    (docs/operations.md, Resources).

    Walks the attributes of objects of this project's packages (``edge``, ``drivers``)
    and the lists, tuples and dicts they hold, `max_depth` levels down. Each page's first
    byte is written back with its own value: the contents do not change. Not thread-safe
    against writers of those arrays: call it on an object no other thread uses yet.
    """
    import numpy as np

    page = 4096
    seen: set[int] = set()
    touched = 0

    def walk(o: object, depth: int) -> None:
        nonlocal touched
        if depth > max_depth or id(o) in seen:
            return
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            if o.flags.c_contiguous and o.flags.writeable and o.nbytes >= page:
                b = o.reshape(-1).view(np.uint8)
                b[::page] = b[::page].copy()  # a copy: numpy skips assigning an array to itself
                touched += o.nbytes
            return
        if isinstance(o, (list, tuple)):
            for x in o:
                walk(x, depth + 1)
        elif isinstance(o, dict):
            for x in o.values():
                walk(x, depth + 1)
        elif (type(o).__module__ or "").split(".")[0] in ("edge", "drivers"):
            # object.__getattribute__: a lazy proxy's __getattr__ (edge.core.lazy) is not called
            try:
                attrs = list(object.__getattribute__(o, "__dict__").values())
            except AttributeError:
                attrs = []
            for name in getattr(type(o), "__slots__", ()):
                try:
                    attrs.append(object.__getattribute__(o, name))
                except AttributeError:
                    pass
            for x in attrs:
                walk(x, depth + 1)

    walk(obj, 0)
    return touched
