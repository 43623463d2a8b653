# The npe2 manifest of cpi-cl's napari plugin (found through the "napari.manifest" entry point
# of the cpi-cl distribution). The filename patterns are the read suffixes of the format
# registry, cpi_cl/volumes/formats.py (tests/test_napari_plugin.py checks they agree); the
# reader itself picks the format through the registry and declines files that are not ours.
name: cpi-cl
display_name: cpi-cl
contributions:
  commands:
    - id: cpi-cl.get_reader
      title: Open a cpi-cl stack or depth map (physical scale, unit and z of every plane)
      python_name: cpi_cl.napari.readers:napari_get_reader
  readers:
    - command: cpi-cl.get_reader
      accepts_directories: true  # an OME-Zarr store is a folder
      filename_patterns:
        - "*.exr"
        - "*.ome.tif"
        - "*.ome.tiff"
        - "*.tif"
        - "*.tiff"
        - "*.ome.zarr"
        - "*.zarr"
        - "*.ome.zarr.zip"
        - "*.zarr.zip"
        - "*.h5"
        - "*.hdf5"
        - "*.npz"
