"""The base of every object that runs OpenCL kernels: :class:`OpenCLProcessing`.

A processing object works on one device (a :class:`~cpi_cl.opencl.runtime.Runtime`, which chose
it) and owns, for its life:

- **a command queue**: its own, in order, profiling only when asked (``profile=True``); or one
  it shares (``queue=``), so that the work of several objects runs in one order (the
  correlation products share the runtime's queue);
- **kernels** by source, name and build options, from the process-wide program cache of
  :mod:`cpi_cl.opencl.runtime`: a source text is compiled once per context and options,
  whichever object asks. A source is a file of ``kernels/`` (``"refocus.cl"``) or OpenCL C
  given as ``text=``;
- **work-group sizes** asked of the compiled kernel (``CL_KERNEL_WORK_GROUP_SIZE``, the
  preferred multiple, its static local memory) and of the device (maximum work-group and
  work-item sizes), never constants; each choice is noted in the runtime's ``work_sizes``
  (shown by ``cpi-cl devices --json``);
- **declared device buffers** (:class:`DeviceBuffers`, by name) with an explicit lifetime:
  allocated or uploaded under a name, reused while large enough (:meth:`~OpenCLProcessing.scratch`),
  freed one by one (:meth:`~OpenCLProcessing.free`), all at once
  (:meth:`~OpenCLProcessing.release_buffers`), or with the object (:meth:`~OpenCLProcessing.close`,
  also at the end of a ``with`` block; closing twice does nothing);
- **profiling, opt-in**: a kernel enqueued by :meth:`~OpenCLProcessing.run` on a profiling queue
  is kept as ``(kernel name, nanoseconds)`` in :attr:`~OpenCLProcessing.events` once it has
  finished (:meth:`~OpenCLProcessing.settle`); without profiling nothing is recorded and nothing
  waits.

The pattern is "prepared once, called with data": a subclass builds in its constructor what
depends only on the problem's shape (kernels, work sizes, buffers of operators, bands of an
accumulator) and per call only uploads, runs and reads back.

Sizes are bytes; a global work size is padded up to a multiple of the local one
(:func:`round_up`) and the kernels check their bounds.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np

from cpi_cl.errors import CPIError, DeviceError, ResourceLimitError
from cpi_cl.opencl.runtime import Runtime, default_runtime

__all__ = ["ACCESS", "DeviceBuffers", "OpenCLProcessing", "round_up"]

#: how kernels may use a buffer (OpenCL memory flags)
ACCESS = ("read_write", "read_only", "write_only")
#: the smallest buffer made (OpenCL refuses a buffer of 0 bytes)
MIN_BUFFER_BYTES = 4
#: settled profiling events kept in :attr:`OpenCLProcessing.events` (the per-kernel totals of
#: :meth:`OpenCLProcessing.kernel_seconds` count every one): a long-lived accumulator enqueues
#: kernels for hours
EVENTS_KEPT = 100_000


def round_up(n: int, multiple: int) -> int:
    """``n`` rounded up to a multiple of ``multiple`` (a global size padded to the local one)."""
    return -(-int(n) // int(multiple)) * int(multiple)


def _flags(access: str) -> int:
    import pyopencl as cl

    mf = cl.mem_flags
    table = {"read_write": mf.READ_WRITE, "read_only": mf.READ_ONLY,
             "write_only": mf.WRITE_ONLY}
    if access not in table:
        raise CPIError(f"buffer access must be one of {', '.join(ACCESS)}, got {access!r}")
    return table[access]


class DeviceBuffers(Mapping):
    """Named device buffers on one OpenCL context, each held until it is freed.

    A mapping ``name -> pyopencl.Buffer``. Declaring a name again frees the buffer it held
    first (device memory is not doubled while the new one is made). Freeing a buffer that
    enqueued kernels still use is safe: OpenCL deletes it once they have finished. A freed
    buffer must not be used or asked about again (some drivers crash on it): hold buffers by
    name, not across a re-declaration of that name. Use as a context manager for buffers that
    live for one pass (every one freed on leaving)."""

    def __init__(self, context: Any) -> None:
        self.context = context
        self._items: dict[str, Any] = {}

    def __getitem__(self, name: str) -> Any:
        return self._items[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    @property
    def nbytes(self) -> int:
        """Device bytes of every buffer held."""
        return sum(int(b.size) for b in self._items.values())

    def allocate(self, name: str, nbytes: int, *, access: str = "read_write") -> Any:
        """A new uninitialised buffer of ``nbytes`` (at least :data:`MIN_BUFFER_BYTES`) under
        ``name``."""
        import pyopencl as cl

        flags = _flags(access)
        self.free(name)
        buf = cl.Buffer(self.context, flags, size=max(int(nbytes), MIN_BUFFER_BYTES))
        self._items[name] = buf
        return buf

    def upload(self, name: str, host: np.ndarray, *, access: str = "read_only") -> Any:
        """A new buffer under ``name`` holding a copy of ``host`` (C order; an empty array
        becomes one zero element of its dtype)."""
        import pyopencl as cl

        flags = _flags(access) | cl.mem_flags.COPY_HOST_PTR
        host = np.ascontiguousarray(host)
        if host.nbytes == 0:
            host = np.zeros(1, host.dtype)
        self.free(name)
        buf = cl.Buffer(self.context, flags, hostbuf=host)
        self._items[name] = buf
        return buf

    def scratch(self, name: str, nbytes: int, *, access: str = "read_write") -> Any:
        """The buffer under ``name`` when it holds at least ``nbytes``, else a new one (the old
        freed first): a repeated call skips the allocation and its first-touch page faults.
        Its contents are whatever was last written."""
        buf = self._items.get(name)
        if buf is None or int(buf.size) < int(nbytes):
            buf = self.allocate(name, nbytes, access=access)
        return buf

    def free(self, name: str) -> None:
        """Release the buffer under ``name`` (nothing when there is none)."""
        buf = self._items.pop(name, None)
        if buf is not None:
            buf.release()

    def close(self) -> None:
        """Release every buffer (the set may be filled again)."""
        for name in list(self._items):
            self.free(name)

    def __enter__(self) -> DeviceBuffers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class OpenCLProcessing:
    """The base of every kernel user of the library (see the module docstring).

    ``runtime``: the device (default :func:`~cpi_cl.opencl.runtime.default_runtime`);
    ``profile``: record kernel times (a queue of its own is opened with profiling; a shared
    queue profiles only if it was opened so); ``queue``: a queue of the runtime's context to
    share instead of opening one.

    Public attributes: :attr:`runtime` (also :attr:`rt`), :attr:`context`, :attr:`device`,
    :attr:`queue`, :attr:`profiling` (whether kernel times are recorded), :attr:`buffers` (the
    declared :class:`DeviceBuffers`), :attr:`events` (settled ``(kernel name, ns)``, newest
    last) and :attr:`closed`."""

    def __init__(self, runtime: Runtime | None = None, *, profile: bool = False,
                 queue: Any = None) -> None:
        import pyopencl as cl

        self.runtime = runtime if runtime is not None else default_runtime()
        self.context = self.runtime.context
        self.device = self.runtime.device
        profiling = cl.command_queue_properties.PROFILING_ENABLE
        if queue is None:
            try:
                queue = cl.CommandQueue(self.context, self.device,
                                        properties=profiling if profile else 0)
            except cl.Error as exc:
                raise DeviceError(f"cannot open a queue on {self.describe()}: {exc}") from exc
        self.queue = queue
        self.profiling = bool(profile) and bool(int(queue.properties) & int(profiling))
        self.buffers = DeviceBuffers(self.context)
        self.events: deque[tuple[str, int]] = deque(maxlen=EVENTS_KEPT)
        self.closed = False
        self._totals: dict[str, int] = {}
        self._pending: deque[tuple[str, Any]] = deque()

    # -- the device ------------------------------------------------------------------------------
    @property
    def rt(self) -> Runtime:
        """:attr:`runtime`, by its short name."""
        return self.runtime

    @property
    def is_cpu(self) -> bool:
        """Whether the kernels take their CPU variants (:attr:`Runtime.is_cpu
        <cpi_cl.opencl.runtime.Runtime.is_cpu>`)."""
        return self.runtime.is_cpu

    def describe(self) -> str:
        """The device in words (name, platform, version)."""
        return self.runtime.describe()

    def check_allocation(self, nbytes: int, what: str) -> None:
        """:class:`~cpi_cl.errors.ResourceLimitError` when one buffer of ``nbytes`` for
        ``what`` exceeds the device's single-allocation limit (``CL_DEVICE_MAX_MEM_ALLOC_SIZE``)."""
        limit = int(self.device.max_mem_alloc_size)
        if nbytes > limit:
            raise ResourceLimitError(
                f"{what} needs {nbytes / 2**20:.0f} MiB in one buffer; the device allows "
                f"{limit / 2**20:.0f} MiB ({self.describe()})")

    @contextmanager
    def device_errors(self, what: str = "OpenCL failure", *,
                      out_of_memory: bool = True) -> Iterator[None]:
        """OpenCL errors raised inside as the package's typed errors: a
        :class:`~cpi_cl.errors.DeviceError` ``"<what> on <device>: <error>"``, or with
        ``out_of_memory`` a :class:`~cpi_cl.errors.ResourceLimitError` for the device running
        out of memory. Other exceptions pass unchanged."""
        import pyopencl as cl

        try:
            yield
        except cl.Error as exc:
            if out_of_memory and isinstance(exc, cl.MemoryError):
                raise ResourceLimitError(f"the OpenCL device ran out of memory: {exc}") from exc
            raise DeviceError(f"{what} on {self.describe()}: {exc}") from exc

    # -- programs and kernels --------------------------------------------------------------------
    def program(self, source: str, options: Sequence[str] = (), *, text: str | None = None):
        """The program of kernel file ``source`` (or of the OpenCL C ``text``, named
        ``source``) built with ``options``: from the process-wide cache (one build per
        context, source text and options)."""
        if text is None:
            return self.runtime.program(source, tuple(options))
        return self.runtime.program(source, tuple(options), text=text)

    def kernel(self, source: str, name: str, options: Sequence[str] = (), *,
               text: str | None = None):
        """The kernel ``name`` of :meth:`program` ``(source, options)``, one object per
        program (kept by the runtime, so every object on it shares it)."""
        if text is None:
            return self.runtime.kernel(source, name, tuple(options))
        return self.runtime.kernel(source, name, tuple(options), text=text)

    def alignment_options(self) -> tuple[str, ...]:
        """Build options for the device's buffer alignment (:meth:`Runtime.alignment_options
        <cpi_cl.opencl.runtime.Runtime.alignment_options>`)."""
        return self.runtime.alignment_options()

    # -- work sizes ------------------------------------------------------------------------------
    def kernel_limits(self, kernel) -> dict:
        """What the device allows for this compiled kernel (``work_group_size``,
        ``preferred_multiple``, ``local_mem_bytes``, ``local_mem_size``,
        ``max_work_item_sizes``)."""
        return self.runtime.kernel_limits(kernel)

    def local_size(self, name: str, kernel, want: int) -> int:
        """A 1-D local size for ``kernel``: the largest power of two <= ``want`` that the
        compiled kernel can run on the device (recorded under ``name``)."""
        return self.runtime.local_size(name, kernel, want)

    def record_work_size(self, name: str, local: Sequence[int], limits: dict,
                         **extra: Any) -> None:
        """Note the local size chosen for kernel ``name`` and the limits it was chosen from."""
        self.runtime.record(name, list(local), limits, **extra)

    def work_group_2d(self, source: str, name: str, shapes: Sequence[tuple[int, int]],
                      options: Callable[[int, int], tuple[str, ...]], what: str, *,
                      text: str | None = None
                      ) -> tuple[Any, tuple[int, int], tuple[str, ...]]:
        """``(kernel, (LX, LY), build options)``: kernel ``name`` of ``source`` (``text`` as for
        :meth:`program`) built with
        ``options(LX, LY)`` for the first work-group shape of ``shapes`` (``(LX, LY)`` pairs,
        largest first) that the device runs: within its work-group limit and its work-item
        limits per dimension, and within the compiled kernel's work-group size and local
        memory. The choice (and the shapes rejected) is recorded; none fits:
        :class:`~cpi_cl.errors.DeviceError` naming ``what``."""
        dev_limit = int(self.device.max_work_group_size)
        items = [int(v) for v in self.device.max_work_item_sizes]
        tried: list[list[int]] = []
        for lx, ly in shapes:
            if lx * ly > dev_limit or lx > items[0] or ly > items[1]:
                continue
            opts = tuple(options(lx, ly))
            knl = self.kernel(source, name, opts, text=text)
            lim = self.kernel_limits(knl)
            if (lx * ly <= lim["work_group_size"]
                    and lim["local_mem_bytes"] <= lim["local_mem_size"]):
                self.record_work_size(name, [lx, ly], lim, options=list(opts), rejected=tried)
                return knl, (lx, ly), opts
            tried.append([lx, ly])
        raise DeviceError(f"no work-group shape of {what} runs on {self.describe()} "
                          f"(tried {tried})")

    # -- buffers ---------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self.closed:
            raise CPIError(f"this {type(self).__name__} is closed")

    def allocate(self, name: str, nbytes: int, *, access: str = "read_write") -> Any:
        """Declare a new uninitialised buffer of ``nbytes`` under ``name``."""
        self._check_open()
        return self.buffers.allocate(name, nbytes, access=access)

    def upload(self, name: str, host: np.ndarray, *, access: str = "read_only") -> Any:
        """Declare a new buffer under ``name`` holding a copy of ``host``."""
        self._check_open()
        return self.buffers.upload(name, host, access=access)

    def scratch(self, name: str, nbytes: int, *, access: str = "read_write") -> Any:
        """The declared buffer ``name`` when it holds ``nbytes``, else a new one (see
        :meth:`DeviceBuffers.scratch`)."""
        self._check_open()
        return self.buffers.scratch(name, nbytes, access=access)

    def free(self, name: str) -> None:
        """Release the declared buffer ``name``."""
        self.buffers.free(name)

    def release_buffers(self) -> None:
        """Release every declared buffer; the object stays usable (buffers are declared again
        when needed)."""
        self.buffers.close()

    def temporary_buffers(self) -> DeviceBuffers:
        """A new, separate set of buffers on this context, for one pass: ``with
        p.temporary_buffers() as tmp: tmp.upload(...)`` frees them all at the end."""
        self._check_open()
        return DeviceBuffers(self.context)

    # -- transfers (on this object's queue) ------------------------------------------------------
    def write(self, buffer: Any, host: np.ndarray) -> None:
        """Copy ``host`` (C order) into ``buffer``; returns once the copy is done."""
        import pyopencl as cl

        cl.enqueue_copy(self.queue, buffer, np.ascontiguousarray(host), is_blocking=True)

    def read(self, host: np.ndarray, buffer: Any, **region: Any) -> None:
        """Copy ``buffer`` into ``host`` after the work enqueued before; returns once done.
        ``region``: pyopencl's rectangular-copy arguments (``buffer_origin``,
        ``host_origin``, ``region``, ``buffer_pitches``, ``host_pitches``)."""
        import pyopencl as cl

        cl.enqueue_copy(self.queue, host, buffer, is_blocking=True, **region)

    def fill(self, buffer: Any, value: np.generic, nbytes: int) -> None:
        """Enqueue setting the first ``nbytes`` of ``buffer`` to ``value`` repeated (e.g.
        ``np.float32(0)``)."""
        import pyopencl as cl

        cl.enqueue_fill_buffer(self.queue, buffer, value, 0, int(nbytes))

    @contextmanager
    def mapped_for_write(self, buffer: Any, shape: Sequence[int],
                         dtype: Any = np.float32) -> Iterator[np.ndarray]:
        """The start of ``buffer`` as a writable host array of ``shape`` and ``dtype`` (its old
        contents discarded: ``WRITE_INVALIDATE_REGION``; zero-copy on devices whose memory
        is host memory), mapped once the work enqueued before is done, unmapped on leaving."""
        import pyopencl as cl

        dtype = np.dtype(dtype)
        array, _ = cl.enqueue_map_buffer(self.queue, buffer,
                                         cl.map_flags.WRITE_INVALIDATE_REGION, 0,
                                         tuple(int(n) for n in shape), dtype, is_blocking=True)
        try:
            yield array
        finally:
            array.base.release()

    def wait(self) -> None:
        """Return once everything enqueued on the queue has finished."""
        self.queue.finish()

    # -- running and profiling -------------------------------------------------------------------
    def run(self, name: str, kernel: Any, global_size: Sequence[int],
            local_size: Sequence[int] | None, *args: Any) -> Any:
        """Enqueue ``kernel`` over ``global_size`` in work-groups of ``local_size`` with
        ``args`` (in the kernel's order) and return its event; with profiling, the event is
        kept under ``name`` until :meth:`settle`."""
        event = kernel(self.queue, tuple(global_size),
                       None if local_size is None else tuple(local_size), *args)
        if self.profiling:
            self._pending.append((name, event))
        return event

    def settle(self, keep: int = 0) -> list[tuple[str, int]]:
        """Wait for the profiled kernels enqueued by :meth:`run`, all but the newest ``keep``,
        and add their ``(kernel name, ns)`` to :attr:`events`; returns those just added
        (nothing without profiling)."""
        done = []
        while len(self._pending) > max(0, int(keep)):
            name, event = self._pending.popleft()
            event.wait()
            ns = int(event.profile.end - event.profile.start)
            self._totals[name] = self._totals.get(name, 0) + ns
            self.events.append((name, ns))
            done.append((name, ns))
        return done

    def kernel_seconds(self, name: str | None = None) -> float:
        """Device seconds of the settled kernels called ``name`` (every kernel when None)."""
        if name is None:
            return sum(self._totals.values()) * 1e-9
        return self._totals.get(name, 0) * 1e-9

    def clear_profile(self) -> None:
        """Forget the settled events and totals (kernels not settled yet stay pending)."""
        self.events.clear()
        self._totals.clear()

    # -- lifetime --------------------------------------------------------------------------------
    def close(self) -> None:
        """Release every declared buffer and drop the kernels not settled; a second call does
        nothing. The queue (shared or not) is left to the garbage collector."""
        if self.closed:
            return
        self._pending.clear()
        self.buffers.close()
        self.closed = True

    def __enter__(self) -> OpenCLProcessing:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
