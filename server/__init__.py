"""The cpi-cl HTTP service (job queue, uploads, results). Built in a later issue."""
