"""HTTP clients of the service (jobs, uploads, live acquisitions), written against the
public API only.

Needs the ``client`` extra (requests, tuspy). May import: :mod:`cpi_cl.errors`,
:mod:`cpi_cl.extras`, :mod:`cpi_cl.system`, :mod:`cpi_cl.volumes`.
"""

from cpi_cl.extras import require

require("client")  # a message naming the extra if requests or tuspy is missing
