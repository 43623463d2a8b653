"""Python client of the cpi-cl service: resumable upload (tus), submit, wait, download.

>>> c = Client("http://127.0.0.1:8765", token)            # doctest: +SKIP
>>> ds = c.upload("gamma.npz")                            # doctest: +SKIP
>>> job = c.submit(ds, optics={"model": "arbitrary-planes", "f": 100, "za": 210, "zb": 190},
...                z=[190, 195, 200], aperture=50)        # doctest: +SKIP
>>> c.wait(job)                                           # doctest: +SKIP
>>> c.download(job, "stack.exr")                          # doctest: +SKIP

Uploads go through ``tuspy`` with a sha256 ``Upload-Checksum`` per chunk and the whole file's
sha256 in the metadata; the upload URL is remembered per file (fingerprint) in a small JSON
file, so calling :meth:`Client.upload` again after an interruption resumes where it stopped.
:meth:`Client.dataset_for` uploads a file only when none of the caller's datasets on the server
already has its sha256 (``GET /datasets?sha256=``).
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import requests

from cpi_cl.errors import CPIError, DeviceError, ServiceProblem
from cpi_cl.system.atomic import atomic_path
from cpi_cl.system.hashing import sha256_file
from cpi_cl.volumes.formats import DOWNLOAD_SUFFIXES, FORMATS, SERVICE_FORMATS, download_format

#: download format for an output file name (longest suffix first); derived from the service
#: formats of :data:`cpi_cl.volumes.formats.FORMATS`
SUFFIX_FORMATS: tuple[tuple[str, str], ...] = tuple(DOWNLOAD_SUFFIXES.items())


#: a Zarr v3 group given as a folder is zipped (stored, deterministic) before the upload; a
#: ``.zarr.zip`` goes as is (the service reads Zarr v3 zips, checked chunk by chunk)
ZARR_FOLDER, ZARR_ZIP = ".zarr", ".zarr.zip"


def check_uploadable(path: str | os.PathLike) -> Path:
    """``path`` as a Path if the service may take it: one dataset file, or a Zarr v3 group
    folder ``NAME.zarr`` (zipped for the upload, :func:`zipped_zarr`); CPIError (with what to do
    instead) for another folder, FileNotFoundError if it does not exist."""
    p = Path(path)
    if p.is_dir():
        if p.name.lower().endswith(ZARR_FOLDER) and (p / "zarr.json").is_file():
            return p
        raise CPIError(f"{p} is a folder; the service takes one dataset file (.npz, .h5, "
                       ".hdf5, .npy or a Zarr v3 .zarr.zip; .tif or .npy frames) or a Zarr v3 "
                       "group folder NAME.zarr (with its zarr.json)")
    if not p.is_file():
        raise FileNotFoundError(f"no such dataset file: {p}")
    return p


@contextlib.contextmanager
def zipped_zarr(folder: Path):
    """A Zarr v3 group folder as one zip (members at the zip root, stored, sorted, fixed
    times: the same folder gives the same bytes, so its sha256 finds an earlier upload) in a
    temporary folder removed afterwards."""
    import tempfile
    import zipfile

    with tempfile.TemporaryDirectory(prefix="cpi-cl-zarr-") as tmp:
        out = Path(tmp) / (folder.name + ".zip")
        with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as zf:
            for f in sorted(q for q in folder.rglob("*") if q.is_file() and not q.is_symlink()):
                info = zipfile.ZipInfo(f.relative_to(folder).as_posix(), (1980, 1, 1, 0, 0, 0))
                info.external_attr = 0o644 << 16
                with open(f, "rb") as src, zf.open(info, "w") as dst:
                    shutil.copyfileobj(src, dst, 1 << 20)
        yield out


@contextlib.contextmanager
def upload_file(path: str | os.PathLike):
    """The file to send for ``path``: itself, or a Zarr folder's zip (:func:`zipped_zarr`)."""
    p = check_uploadable(path)
    if p.is_dir():
        with zipped_zarr(p) as z:
            yield z
    else:
        yield p


class ServiceError(ServiceProblem):
    """The service answered with a problem (RFC 9457); ``status`` and ``problem`` tell which."""


def _raise_for(resp: requests.Response) -> None:
    ServiceError.raise_for(resp)


def file_sha256(path: str | os.PathLike) -> str:
    return sha256_file(path)


def format_for(path: str | os.PathLike) -> str:
    """The ``?f=`` format of an output file name (``stack.exr`` -> ``exr``)."""
    fmt = download_format(path)
    if fmt is None:
        names = [FORMATS[n].download_suffixes[-1] for n in SERVICE_FORMATS]
        raise CPIError(f"cannot tell the format of {Path(path).name!r}; use "
                       f"{', '.join(names[:-1])} or {names[-1]}")
    return fmt.name


class Client:
    """A session with one server. ``token`` defaults to ``$CPI_CL_TOKEN`` (None: no auth)."""

    def __init__(self, url: str, token: str | None = None, *, timeout: float = 60.0,
                 url_store: str | os.PathLike | None = None) -> None:
        self.url = url.rstrip("/")
        self.token = token if token is not None else os.environ.get("CPI_CL_TOKEN")
        self.timeout = timeout
        self.http = requests.Session()
        if self.token:
            self.http.headers["Authorization"] = f"Bearer {self.token}"
        self.url_store = Path(url_store) if url_store else (
            Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "cpi-cl"
            / "tus-urls.json")

    # -- plumbing ----------------------------------------------------------------------------
    def request(self, method: str, path: str, **kw) -> requests.Response:
        kw.setdefault("timeout", self.timeout)
        resp = self.http.request(method, self.url + path, **kw)
        _raise_for(resp)
        return resp

    def get(self, path: str, **kw) -> dict:
        return self.request("GET", path, **kw).json()

    # -- uploads -----------------------------------------------------------------------------
    def upload(self, path: str | os.PathLike, *, chunk_size: int = 8 << 20,
               metadata: dict[str, str] | None = None, resume: bool = True,
               stop_at: int | None = None, sha256: str | None = None) -> str:
        """Upload a dataset file (or a Zarr v3 group folder, zipped on the way) through tus;
        returns the dataset id. ``stop_at`` stops after
        that many bytes (the upload stays resumable; returns the upload id then). ``sha256``:
        the file's digest if already computed (hex)."""

        with upload_file(path) as p:
            return self._upload(p, chunk_size=chunk_size, metadata=metadata, resume=resume,
                                stop_at=stop_at, sha256=sha256 if p == Path(path) else None)

    def _upload(self, p: Path, *, chunk_size: int = 8 << 20,
                metadata: dict[str, str] | None = None, resume: bool = True,
                stop_at: int | None = None, sha256: str | None = None) -> str:
        from tusclient import client as tus_client
        from tusclient.exceptions import TusCommunicationError
        from tusclient.storage import filestorage

        digest = sha256 or file_sha256(p)
        meta = {"filename": p.name, "sha256": digest, **(metadata or {})}
        tc = tus_client.TusClient(f"{self.url}/uploads", headers=dict(self.http.headers))
        storage = None
        if resume:
            self.url_store.parent.mkdir(parents=True, exist_ok=True)
            storage = filestorage.FileStorage(str(self.url_store))
        key = _Fingerprint(digest)

        def uploader():
            return _sha256_uploader()(
                file_path=str(p), client=tc, chunk_size=chunk_size, metadata=meta,
                store_url=resume, url_storage=storage, fingerprinter=key, upload_checksum=True)

        try:
            try:
                up = uploader()
            except TusCommunicationError as exc:
                # a remembered URL the server no longer has (expired, rejected): start afresh
                if storage is None or exc.status_code not in (404, 410):
                    raise
                storage.remove_item(key.get_fingerprint(None))
                up = uploader()
            up.upload(stop_at=stop_at)
            if storage is not None and up.offset >= up.get_file_size():
                storage.remove_item(key.get_fingerprint(None))
        except TusCommunicationError as exc:
            raise _tus_error(exc) from exc
        finally:
            if storage is not None:
                storage.close()
        return up.url.rstrip("/").rsplit("/", 1)[-1]

    def find_dataset(self, sha256: str, *, kind: str | None = None,
                     suffix: str | None = None) -> dict | None:
        """The newest of your datasets whose file has ``sha256`` (hex), of ``kind`` and with a
        file name ending in ``suffix`` when given (the suffix picks the server's reader), or
        None."""
        digest = sha256.lower()
        rows = self.get("/datasets", params={"sha256": digest})["datasets"]
        for d in rows:  # filtered again: a server without ?sha256= lists every dataset
            if d.get("sha256") != digest or (kind is not None and d.get("kind") != kind):
                continue
            if suffix is None or str(d.get("filename", "")).lower().endswith(suffix.lower()):
                return d
        return None

    def dataset_for(self, path: str | os.PathLike, *, kind: str = "gamma",
                    reuse: bool = True, **upload_options) -> tuple[str, bool]:
        """``(dataset id, reused)``: one of your datasets holding exactly the bytes of ``path``
        (same sha256, same kind and suffix), else a fresh upload (``reuse=False``: always).
        ``upload_options`` go to :meth:`upload`; with ``metadata`` (which changes how the
        server reads the file) nothing is reused."""
        with upload_file(path) as p:
            digest = file_sha256(p)
            if reuse and not upload_options.get("metadata"):
                found = self.find_dataset(digest, kind=kind, suffix=p.suffix)
                if found is not None:
                    return found["id"], True
            return self._upload(p, sha256=digest, **upload_options), False

    def register_shared(self, path: str, **metadata) -> str:
        """Register a file under the server's shared root; returns the dataset id."""
        return self.request("POST", "/datasets", json={"path": path, **metadata}).json()["id"]

    def dataset(self, dataset_id: str) -> dict:
        return self.get(f"/datasets/{dataset_id}")

    # -- jobs --------------------------------------------------------------------------------
    def submit(self, dataset: str, *, optics: dict, z: list[float] | None = None,
               process: str = "refocus", idempotency_key: str | None = None, **inputs) -> str:
        """Submit a job; returns its id. ``inputs`` as in the process description
        (``z_range``, ``transform``, ``aperture``, ``correction``, ``flip_b``...)."""
        body = {"inputs": {"dataset": dataset, "optics": optics, **inputs}}
        if z is not None:
            body["inputs"]["z"] = list(map(float, z))
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        resp = self.request("POST", f"/processes/{process}/execution", json=body,
                            headers=headers)
        return resp.json()["jobID"]

    def status(self, job_id: str) -> dict:
        return self.get(f"/jobs/{job_id}")

    def wait(self, job_id: str, *, progress: bool | Callable[[dict], None] = True,
             poll: float = 0.25, timeout: float | None = None) -> dict:
        """Poll until the job finishes; shows a progress bar (stderr) unless ``progress`` is
        False or a callback. Raises :class:`ServiceError`-like CPIError if it did not succeed."""
        bar = None
        if progress is True:
            from tqdm import tqdm

            # counted in planes (the job's ``planes: {done, total}``), so the rate reads
            # planes/s; a job that does not say its total yet shows no bar length
            bar = tqdm(total=None, desc=f"job {job_id[:8]}", unit="plane", leave=False)
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while True:
                st = self.status(job_id)
                if bar is not None:
                    planes = st.get("planes") or {}
                    if planes.get("total") and bar.total != planes["total"]:
                        bar.total = int(planes["total"])
                        bar.refresh()
                    bar.update(int(planes.get("done") or 0) - bar.n)
                    bar.set_postfix_str(st["status"])
                elif callable(progress):
                    progress(st)
                if st["status"] in ("successful", "failed", "dismissed"):
                    break
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"job {job_id} still {st['status']} after {timeout} s")
                time.sleep(poll)
        finally:
            if bar is not None:
                bar.close()
        if st["status"] != "successful":
            text = f"job {job_id} {st['status']} ({st.get('reason', '')}): {st.get('message', '')}"
            if st.get("reason") == "system-error" and \
                    str(st.get("message", "")).startswith("DeviceError"):
                raise DeviceError(text)  # the CLI's device-failure exit code (3), not bad input
            raise CPIError(text)
        return st

    def results(self, job_id: str) -> dict:
        return self.get(f"/jobs/{job_id}/results")

    def download(self, job_id: str, path: str | os.PathLike, *, fmt: str | None = None,
                 overwrite: bool = False) -> Path:
        """Download a result (format from ``path``'s suffix unless ``fmt``) atomically, and
        check it against the server's ``Repr-Digest``."""
        fmt = fmt or format_for(path)
        out = Path(path)
        with self.http.get(f"{self.url}/jobs/{job_id}/results", params={"f": fmt},
                           stream=True, timeout=self.timeout) as resp:
            _raise_for(resp)
            want = resp.headers.get("repr-digest", "")
            h = hashlib.sha256()
            with atomic_path(out, overwrite=overwrite) as tmp, open(tmp, "wb") as fh:
                for block in resp.iter_content(1 << 20):
                    fh.write(block)
                    h.update(block)
                got = "sha-256=:" + base64.b64encode(h.digest()).decode() + ":"
                if want and want != got:
                    raise CPIError(f"download of {out.name} is corrupt ({got} != {want})")
        return out

    def cancel(self, job_id: str) -> dict:
        return self.request("DELETE", f"/jobs/{job_id}").json()

    def live(self, geometry: dict | None = None, **kw):
        """A live acquisition on this server (:class:`cpi_cl.clients.live_client.LiveSession`):
        ``with client.live(geometry) as s: s.push(frames_a, frames_b)``."""
        from cpi_cl.clients.live_client import live_session

        return live_session(self, geometry, **kw)


class _Fingerprint:
    """tuspy fingerprint of a file: its sha256 (tuspy's own uses only the first 64 KiB)."""

    def __init__(self, digest: str) -> None:
        self.digest = digest

    def get_fingerprint(self, fs) -> str:
        return f"sha256:{self.digest}"


def _tus_error(exc) -> ServiceError:
    body = None
    content = getattr(exc, "response_content", None)
    if content:
        import json

        try:
            body = json.loads(content)
        except ValueError:
            body = None
    return ServiceError(getattr(exc, "status_code", None) or 0, body, str(exc))


def _sha256_uploader():
    from tusclient.uploader import Uploader

    class _Sha256Uploader(Uploader):
        """tuspy's uploader with sha256 (not sha1) chunk checksums."""

        CHECKSUM_ALGORITHM_PAIR = ("sha256", hashlib.sha256)

    return _Sha256Uploader
