"""Exception types. Every error a user can cause is a :class:`CPIError` with a message naming it."""


class CPIError(ValueError):
    """Base class of the errors caused by bad input (shapes, values, geometry, files)."""


class GeometryError(CPIError):
    """Impossible or degenerate refocusing geometry (singular B, non-finite coefficients...)."""


class DatasetError(CPIError):
    """A correlation dataset that is malformed: wrong ndim or shape, NaN/Inf, bad pitches."""


class ResourceLimitError(CPIError):
    """A request whose grids or buffers would not fit the configured memory limits."""


class DeviceError(RuntimeError):
    """No usable OpenCL platform/device, or a device-side failure."""


class FramesError(CPIError):
    """Frame stacks that cannot be correlated: unreadable, truncated or lying files, unsupported
    dtypes, empty stacks, NaN frames, mismatched frame counts, regions outside the sensor."""
