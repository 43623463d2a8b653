"""Volumetric outputs of a refocused stack, and what reads them back.

Formats (the file name picks one, the one registry :data:`cpi_cl.volumes.formats.FORMATS`):

* ``.exr``   OpenEXR multi-part, one part per plane on its own grid (:mod:`.exr`);
* ``.ome.tif`` / ``.ome.tiff``  OME-TIFF (BigTIFF) of the common-grid cube (:mod:`.ometiff`);
* ``.tif`` / ``.tiff``  ImageJ hyperstack of the common-grid cube (:mod:`.imagej`);
* ``.ome.zarr``  OME-Zarr 0.4 with a 2x pyramid (:mod:`.omezarr`);
* ``.h5``    HDF5 with the native planes and the cube (:mod:`.hdf5`);
* ``.npz``   the project's stack ``.npz`` (:mod:`cpi_cl.volumes.stack`).

Conventions everywhere: axis order ZYX (``volume[z, y, x]``, ``image[y, x]``); coordinates are
pixel centres in object-space length units (``unit``: the dataset's, :mod:`cpi_cl.model.units`, or
``unknown``: never assumed); row 0 is the smallest y and column 0 the smallest x. Heavy
third-party modules are imported only by the module that needs them, so ``import cpi_cl.volumes``
is cheap.

Also the stack itself (:mod:`~cpi_cl.volumes.stack`), the output-format registry
(:mod:`~cpi_cl.volumes.formats`), :func:`~cpi_cl.volumes.outputs.write_stack` and a job's
result folder (:mod:`~cpi_cl.volumes.results`).

May import: :mod:`cpi_cl.errors`, :mod:`cpi_cl.system`, :mod:`cpi_cl.model`,
:mod:`cpi_cl.files`.
"""

from cpi_cl.volumes.grid import Volume, stack_from_volume, volume_from_stack

__all__ = ["Volume", "stack_from_volume", "volume_from_stack"]
