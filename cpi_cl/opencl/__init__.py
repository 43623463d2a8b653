"""OpenCL below every kernel user: the device probe and ranking, contexts, queues,
the program cache and work sizes, the ICD set-up, the kernel sources' location, and
:class:`~cpi_cl.opencl.processing.OpenCLProcessing`, the base every object that runs kernels
is built on (its queue, kernels, work sizes, declared buffers and opt-in profiling).

May import: :mod:`cpi_cl.errors`, :mod:`cpi_cl.system`.
"""
