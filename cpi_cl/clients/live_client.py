"""Python client of the service's live acquisitions (``/live``): push frames as they are taken.

>>> geometry = {"shape_a": [64, 64], "shape_b": [64, 64], "dtype": "uint16",
...             "pitch_a": 0.2, "pitch_b": 0.2, "unit": "mm",
...             "optics": {"model": "arbitrary-planes", "f": 100, "za": 210, "zb": 190},
...             "z": [190, 195, 200], "aperture": 50, "preview_every": 256}
>>> with LiveSession(url, token, geometry) as s:           # doctest: +SKIP
...     for a, b in camera_blocks():                       # [N, h, w] each, uint16
...         s.push(a, b)
...     print(s.wait_preview(s.frames)["planes"][0]["snr"])
>>> s.dataset                                              # doctest: +SKIP

Leaving the ``with`` block without an exception finishes the acquisition (``POST
/live/{id}/finish``: it becomes a dataset, ``s.dataset`` its id; ``refocus=True`` also submits
a refocus job); with an exception it is left as it is (it resumes with
``LiveSession(url, token, live_id=...)``, or expires and keeps its frames). Every block is
sent with ``Live-Frame-Offset``, so a block retried after a dropped connection or a server
restart is never counted twice. Frames are ``[N, h, w]`` (``[N, w]`` for 1D detectors) of the
geometry's dtype; they are sent little-endian, A's frames then B's (the body layout of
``server/live.py``). An acquisition of one sensor (``shape_b`` null: D_A and D_B are its
``roi_a`` and ``roi_b``) takes ``s.push(frames)``, each frame sent once. ``dtype: "bit1"``
acquisitions take 0/1 frames (bool or integer ``[N, (h,) w]``, bit-packed here with
``np.packbits`` along rows, most significant bit first) or frames already packed that way
(uint8 ``[N, (h,) ceil(w / 8)]``); the server counts them exactly (popcount).
"""

from __future__ import annotations

import io
import json
import os
import time
from collections.abc import Iterator

import numpy as np
import requests

from cpi_cl.errors import CPIError, ServiceProblem

#: attempts per block on a connection error or a 5xx answer (the offset makes retries safe)
RETRIES = 5


class LiveError(ServiceProblem):
    """The service refused a live request; ``status`` and ``problem`` (RFC 9457) tell why."""


def _check(resp: requests.Response) -> requests.Response:
    LiveError.raise_for(resp)
    return resp


class LiveSession:
    """One live acquisition: a new one from ``geometry`` (the ``POST /live`` JSON), or the
    existing ``live_id``. ``token`` defaults to ``$CPI_CL_TOKEN``."""

    def __init__(self, base_url: str, token: str | None = None, geometry: dict | None = None,
                 *, live_id: str | None = None, timeout: float = 60.0,
                 finish_on_exit: bool = True, refocus: bool = False) -> None:
        if (geometry is None) == (live_id is None):
            raise CPIError("give either a geometry (a new acquisition) or live_id (an existing "
                           "one)")
        self.url = base_url.rstrip("/")
        self.token = token if token is not None else os.environ.get("CPI_CL_TOKEN")
        self.timeout = timeout
        self.finish_on_exit = finish_on_exit
        self.refocus = refocus
        self.http = requests.Session()
        if self.token:
            self.http.headers["Authorization"] = f"Bearer {self.token}"
        self.geometry = geometry
        self.id: str | None = live_id
        self.info: dict = {}
        self.dataset: str | None = None
        self.job: dict | None = None

    # -- plumbing ----------------------------------------------------------------------------
    def _req(self, method: str, path: str, **kw) -> requests.Response:
        kw.setdefault("timeout", self.timeout)
        return _check(self.http.request(method, self.url + path, **kw))

    @property
    def path(self) -> str:
        if self.id is None:
            raise CPIError("the acquisition is not open yet (use `with` or call open())")
        return f"/live/{self.id}"

    def open(self) -> LiveSession:
        """Create the acquisition (or read the existing one's status)."""
        if self.id is None:
            self.info = self._req("POST", "/live", json=self.geometry).json()
            self.id = self.info["id"]
        else:
            self.status()
        return self

    def status(self) -> dict:
        self.info = self._req("GET", self.path).json()
        return self.info

    @property
    def frames(self) -> int:
        """Frames the server has acknowledged (as of the last answer)."""
        return int(self.info.get("frames", 0))

    # -- frames ------------------------------------------------------------------------------
    def push(self, frames_a, frames_b=None) -> int:
        """Send ``frames_a`` and ``frames_b`` (``[N, ...]`` each) in blocks of at most the
        server's ``max_block_frames``; returns the acknowledged frame count. An acquisition of
        one sensor (``shape_b`` null: D_A and D_B are two ROIs of it) takes ``frames_a`` only.
        ``dtype: "bit1"``: frames are 0/1 (bool or integer) ``[N, h, w]`` and are bit-packed
        here, or already packed uint8 rows ``[N, h, ceil(w / 8)]`` (MSB first)."""
        info = self.info or self.status()
        a = np.asarray(frames_a)
        b = None if frames_b is None else np.asarray(frames_b)
        if info.get("single_sensor"):
            if b is not None:
                raise CPIError("this acquisition takes one sensor's frames (D_A and D_B are two "
                               "ROIs of it): push(frames) without frames_b")
            parts = [wire_frames(info, "a", a)]
        else:
            if b is None:
                raise CPIError("this acquisition has two sensors: push(frames_a, frames_b)")
            parts = [wire_frames(info, "a", a), wire_frames(info, "b", b)]
            if a.shape[0] != b.shape[0]:
                raise CPIError(f"{a.shape[0]} frames of D_A and {b.shape[0]} of D_B")
        step = int(info["max_block_frames"])
        for k0 in range(0, a.shape[0], step):
            k1 = min(k0 + step, a.shape[0])
            self.push_block(b"".join(p[k0:k1].tobytes() for p in parts), self.frames)
        return self.frames

    def push_block(self, body: bytes, offset: int) -> dict:
        """Send one raw block whose first frame is number ``offset``; retried on connection
        errors and 5xx answers (a block acknowledged before is acknowledged again, not added)."""
        last: Exception | None = None
        for attempt in range(RETRIES):
            try:
                resp = self.http.post(
                    self.url + self.path + "/frames", data=body, timeout=self.timeout,
                    headers={"Content-Type": "application/octet-stream",
                             "Live-Frame-Offset": str(offset)})
            except requests.ConnectionError as exc:
                last = exc
            else:
                if resp.status_code < 500 and resp.status_code != 423:
                    out = _check(resp).json()
                    self.info["frames"] = out["frames"]
                    return out
                last = LiveError(resp.status_code, None, resp.text[:300])
            time.sleep(min(0.5 * 2 ** attempt, 8.0))
        raise CPIError(f"the block at frame {offset} was not acknowledged after {RETRIES} "
                       f"attempts: {last}")

    # -- previews ----------------------------------------------------------------------------
    def events(self, timeout: float = 60.0, deadline: float | None = None
               ) -> Iterator[tuple[str, dict]]:
        """``(event, data)`` from ``GET /live/{id}/events`` (``state`` and ``preview``); stops
        when the server ends the stream, after ``timeout`` s without a byte, or (``deadline``,
        a ``time.monotonic()`` value) once past it, keep-alive comments included."""
        with self.http.get(self.url + self.path + "/events", stream=True,
                           timeout=(self.timeout, timeout)) as resp:
            _check(resp)
            yield from parse_sse(_until(resp.iter_lines(decode_unicode=True), deadline))

    def preview(self) -> dict | None:
        """The latest preview document, or None before the first."""
        try:
            return self._req("GET", self.path + "/preview").json()
        except LiveError as exc:
            if exc.status == 404 and exc.problem.get("type", "").endswith("no-preview-yet"):
                return None
            raise

    def wait_preview(self, frames: int, timeout: float = 120.0) -> dict:
        """The first preview of at least ``frames`` frames (from the event stream). CPIError
        after ``timeout`` s, or at once when the server reports that a preview failed."""
        deadline = time.monotonic() + timeout
        p = self.preview()
        if p is not None and p["frames"] >= frames:
            return p
        while time.monotonic() < deadline:
            try:
                for kind, data in self.events(timeout=max(1.0, deadline - time.monotonic()),
                                              deadline=deadline):
                    if kind == "preview" and data["frames"] >= frames:
                        return data
                    if kind == "state" and data.get("preview_error"):
                        raise CPIError(f"the live preview failed: {data['preview_error']}")
            except requests.ConnectionError:
                time.sleep(0.5)
        raise CPIError(f"no preview of {frames} frames within {timeout:g} s")

    def plane(self, k: int) -> np.ndarray:
        """Plane ``k`` of the latest preview, float32 ``[y, x]`` (``[x]`` for 2D Gamma)."""
        return np.load(io.BytesIO(self._req("GET", f"{self.path}/planes/{k}.npy").content))

    def depth(self) -> np.ndarray:
        """Depth map of the latest preview (z of best focus, NaN where untextured)."""
        return np.load(io.BytesIO(self._req("GET", f"{self.path}/depth.npy").content))

    def gamma(self) -> np.ndarray:
        """Gamma of the frames acknowledged so far (float32, correlate's axis order)."""
        return np.load(io.BytesIO(self._req("GET", f"{self.path}/gamma.npy").content))

    # -- end ---------------------------------------------------------------------------------
    def finish(self, refocus: bool | None = None) -> dict:
        """Make the acquisition a dataset (``self.dataset``); ``refocus`` also submits a job
        (``self.job``). Safe to call again."""
        out = self._req("POST", self.path + "/finish",
                        json={"refocus": self.refocus if refocus is None else bool(refocus)},
                        timeout=max(self.timeout, 600.0)).json()
        self.info = out["live"]
        self.dataset = out["dataset"]["id"]
        self.job = out.get("job")
        return out

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> LiveSession:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None and self.finish_on_exit:
                self.finish()
        finally:
            self.close()


def wire_frames(info: dict, det: str, frames) -> np.ndarray:
    """``frames`` of detector ``det`` (``"a"``/``"b"``) as the acquisition's wire layout
    (C-order, little-endian, ``[N, *storage_shape]``), checked against its status ``info``.
    ``bit1``: 0/1 frames ``[N, (h,) w]`` are packed (``np.packbits`` along rows, MSB first);
    packed uint8 rows pass as they are."""
    x = np.asarray(frames)
    shape = info[f"shape_{det}"] if not info.get("single_sensor") else info["shape_a"]
    store = info.get(f"storage_shape_{det}") or info.get("storage_shape_a") or shape
    name = f"frames_{det}"
    if info["dtype"] == "bit1":
        if x.ndim == len(shape) + 1 and list(x.shape[1:]) == list(shape):
            if x.dtype != np.bool_ and x.dtype.kind not in "ui":
                raise CPIError(f"{name}: 1-bit frames are bool or integer 0/1, got {x.dtype}")
            if x.size and (x.dtype != np.bool_) and (int(x.min()) < 0 or int(x.max()) > 1):
                raise CPIError(f"{name}: 1-bit frames hold only 0 and 1")
            return np.packbits(np.asarray(x, dtype=bool), axis=-1)
        if x.dtype == np.uint8 and x.ndim == len(store) + 1 and list(x.shape[1:]) == list(store):
            return np.ascontiguousarray(x)
        raise CPIError(f"{name}: expected 0/1 frames [N, {', '.join(map(str, shape))}] or "
                       f"packed rows [N, {', '.join(map(str, store))}] uint8, got "
                       f"{list(x.shape)} {x.dtype}")
    dtype = np.dtype(info["dtype"])
    if x.ndim != len(shape) + 1 or list(x.shape[1:]) != list(shape):
        raise CPIError(f"{name}: expected [N, {', '.join(map(str, shape))}], got shape "
                       f"{list(x.shape)}")
    if x.dtype != dtype:
        raise CPIError(f"{name}: dtype {x.dtype}, the acquisition takes {dtype}")
    return np.ascontiguousarray(x, dtype=dtype.newbyteorder("<"))


def _until(lines: Iterator, deadline: float | None) -> Iterator:
    """``lines`` until ``deadline`` (``time.monotonic()``; None: all of them)."""
    for line in lines:
        yield line
        if deadline is not None and time.monotonic() > deadline:
            return


def parse_sse(lines) -> Iterator[tuple[str, dict]]:
    """``(event, JSON data)`` of a text/event-stream given line by line (comments skipped)."""
    kind, data = "message", []
    for line in lines:
        if line is None:
            continue
        if line == "":
            if data:
                yield kind, json.loads("\n".join(data))
            kind, data = "message", []
        elif line.startswith(":"):
            continue
        else:
            field, _, value = line.partition(":")
            value = value.removeprefix(" ")
            if field == "event":
                kind = value
            elif field == "data":
                data.append(value)


def live_session(client, geometry: dict | None = None, **kw) -> LiveSession:
    """A :class:`LiveSession` on ``client``'s server with its token and timeout (what
    ``Client.live(geometry)`` returns)."""
    kw.setdefault("timeout", client.timeout)
    return LiveSession(client.url, client.token, geometry, **kw)
