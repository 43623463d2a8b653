"""cpi-cl: refocusing of correlation plenoptic imaging (CPI) data with OpenCL.

Conventions used throughout (see README):

* 2D correlation functions are ``gamma[xa, xb]`` (1D detectors); 4D ones are
  ``gamma[ya, xa, yb, xb]`` (two image sensors, row-major images).
* Pixel ``n`` of a detector axis with ``N`` pixels of pitch ``delta`` has its centre at
  ``(n - (N - 1) / 2) * delta + offset``.
* Refocused images are ``image[y, x]`` (or ``image[x]`` for a 2D gamma), row 0 at the smallest y,
  sampled on pixel centres ``x_j = x_c + (j - (M - 1) / 2) * dx``.
"""

from cpi_cl.errors import (
    CPIError,
    DatasetError,
    DeviceError,
    FramesError,
    GeometryError,
    ResourceLimitError,
)

__version__ = "0.1.0"

__all__ = [
    "CPIError",
    "DatasetError",
    "DeviceError",
    "FramesError",
    "GeometryError",
    "ResourceLimitError",
    "__version__",
]
