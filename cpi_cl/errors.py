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


class ServiceProblem(CPIError):
    """The service answered with a problem (RFC 9457); ``status`` (the HTTP status) and
    ``problem`` (the problem document, ``{}`` when the body was none) tell which."""

    def __init__(self, status: int, problem: dict | None, text: str = "") -> None:
        self.status = status
        self.problem = problem or {}
        detail = self.problem.get("detail") or text or "no detail"
        super().__init__(f"service answered {status}: {detail}")

    @classmethod
    def raise_for(cls, resp) -> None:
        """Raise ``cls`` for an HTTP response (``status_code``, ``json()``, ``text``) of 400 or
        more; nothing otherwise."""
        if resp.status_code < 400:
            return
        try:
            body = resp.json()
        except ValueError:
            body = None
        raise cls(resp.status_code, body if isinstance(body, dict) else None, resp.text[:500])
