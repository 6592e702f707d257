"""Dynamic programming: the backup (paper eq. 3-4), the HDF5 table files, the build and its
progress, on this machine or on a Dask cluster. Imports ``solver.model`` only."""
