"""``/live``: acquisitions whose frames are pushed while they are taken, with live previews.

``POST /live`` (JSON :class:`LiveRequest`: detector shapes, frame dtype, pitches, unit, ROIs,
binning, kappa, optics and planes as for ``refocus``) creates an acquisition; its id names it in
every other route. Frames are pushed in blocks::

    POST /live/{id}/frames
    Content-Type: application/octet-stream
    Live-Frame-Offset: K            (optional: index of the block's first frame, 0-based)
    body: N frames of D_A, then N frames of D_B

Each detector's frames are C-order ``[N, h, w]`` (``[N, w]`` for 1D detectors) of the declared
dtype, little-endian, full sensor (the ROI and binning are applied by the server), so the body
has ``N * (frame_bytes_a + frame_bytes_b)`` bytes (``GET /live/{id}`` gives both sizes and the
largest block, ``max_block_frames``). ``dtype: "bit1"`` declares bit-packed 1-bit frames: each
row of ``w`` pixels is ``ceil(w / 8)`` bytes, most significant bit first, padded to a whole byte
(``np.packbits(frames, axis=-1)``, the layout ``cpi-cl correlate --bit-packed`` reads); they are
counted exactly by AND + popcount (:class:`~cpi_cl.correlation.binary.BinaryCorrelator`) and
Gamma is the float64 definition rounded once (:mod:`.live_state`). With ``shape_b``
omitted (null), D_A and D_B are ``roi_a`` and ``roi_b`` of the one sensor ``shape_a``: the body
is N frames of that sensor, pushed once (``frame_bytes_b`` is 0).

A block is appended to the acquisition's journal in the data folder (fsynced), merged into the
running moments exactly as ``cpi-cl correlate`` merges a chunk (:mod:`.live_state`), and
only then acknowledged; every ``checkpoint_seconds`` the moments are checkpointed atomically and
the journal emptied. An acknowledged frame survives a killed server, which resumes every
acquisition from its checkpoint and journal at start-up. With ``Live-Frame-Offset`` a retried
block is never counted twice: an offset equal to the frame count appends, a block that lies
wholly below it is acknowledged again without being added (``duplicate: true``), anything else
is 409 with the count.

Every ``preview_every`` frames (and, with ``preview_seconds``, also when that many seconds
passed since the last preview and frames came in since) the current Gamma is refocused at the
planes with one prepared operator per acquisition (:mod:`.live_preview`), with a per-plane
noise estimate from the two interleaved half-sums (even and odd blocks of ``noise_block``
frames) and a depth map; ``GET /live/{id}/events`` (Server-Sent Events) announces each one
(``event: preview``, JSON data) and every change of state (``event: state``). The images
download as ``/live/{id}/planes/{k}.png`` or ``.npy``, ``/live/{id}/depth.png`` / ``.npy``, the
current Gamma as ``/live/{id}/gamma.npy``.

``POST /live/{id}/finish`` writes the HDF5 dataset file (``cpi-cl correlate``'s layout, its
diagnostics included) and registers it as a dataset with the acquisition's id, optionally
submitting a refocus job at the acquisition's planes. An acquisition that gets no frames for
``expire_seconds`` expires: it takes no more frames but keeps its moments, and can still be
finished. An expired or finished acquisition is removed ``retention_seconds`` (default 7 days)
after it expired or finished: its folder under ``data_dir/live`` (moments checkpoint, journal,
state) is deleted and it leaves ``GET /live`` (a finished one's dataset stays). ``GET /live``
lists the caller's acquisitions, newest first. Auth as every route (another user's acquisition
is a 404); quota and free space are checked when it is created (its dataset's size is known from
the geometry) and again at finish.

The package: :mod:`.inputs` (the request models, storage and layouts), :mod:`.acquisition`
(one acquisition: state, journal and checkpoints through :mod:`.moments`, previews through
:mod:`.previews`), :mod:`.events` (the changes the event stream awaits), :mod:`.manager` (every
acquisition, limits, quota, threads, finishing) and :mod:`.routes` (the HTTP routes).
"""

from .routes import LiveGuard, router, start, stop

__all__ = ["LiveGuard", "router", "start", "stop"]
