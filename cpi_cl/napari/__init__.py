"""The napari plugin: readers that open every stack file cpi-cl writes as napari layers.

The npe2 manifest ``napari.yaml`` (in this folder) names one reader command,
:func:`cpi_cl.napari.readers.napari_get_reader`, for the suffixes of the output-format registry
(:mod:`cpi_cl.volumes.formats`). A stack opens as one image layer ``[z, y, x]`` (``[z, x]`` for a
2D-gamma stack) with its physical scale and origin in the stack's length unit, the z of every
plane in the layer's metadata, and the depth map written beside it (``depth.tif``) as a second
layer. napari itself is never imported here: the readers return napari's layer data tuples,
plain data that napari (or npe2's reader API, in the tests) turns into layers.

It sits above :mod:`cpi_cl.volumes` and reads through its readers and metadata helpers.

May import: :mod:`cpi_cl.errors`, :mod:`cpi_cl.model`, :mod:`cpi_cl.files`,
:mod:`cpi_cl.volumes`; never the service (:mod:`cpi_cl.server`).
"""
