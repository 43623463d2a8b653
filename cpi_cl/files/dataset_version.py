"""The version of the dataset file layout (``cpi_cl_format_version``): what
:mod:`cpi_cl.correlation.h5file` writes and every reader (:func:`cpi_cl.files.dataset.load_dataset`,
:mod:`cpi_cl.files.dataset_files`) checks before it reads, so that a file of a newer layout is
refused
rather than misread. Its own module so that loading a dataset needs nothing of the correlation
package (which builds on :mod:`cpi_cl.files.dataset`)."""

from __future__ import annotations

from cpi_cl.errors import DatasetError

FORMAT_VERSION = 1


def check_version(value, where) -> None:
    """Refuse files written in a newer, incompatible layout (``where`` names the file in the
    message)."""
    try:
        v = int(value)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{where}: unreadable cpi_cl_format_version {value!r}") from exc
    if v > FORMAT_VERSION:
        raise DatasetError(f"{where}: dataset layout version {v} is newer than this cpi-cl "
                           f"reads ({FORMAT_VERSION}); upgrade cpi-cl")
