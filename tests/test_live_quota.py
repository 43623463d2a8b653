"""A finished live acquisition's dataset is charged to its owner's quota in the transaction that
inserts it (``Store.add_dataset(row, quota_bytes=...)``, the check ``register_upload`` makes), so
an upload registered, or another acquisition finished, between its check and its insert cannot
take the user past the quota. The interleavings are forced with events through the real
LiveManager, app and SQLite store (no timing); the 413 through a real ``cpi-cl serve``."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
import requests
from cpi_cl.server.app import create_app
from cpi_cl.server.auth import Principal
from cpi_cl.server.config import Settings
from cpi_cl.server.live.inputs import LiveRequest
from cpi_cl.server.live.manager import LiveManager
from cpi_cl.server.problems import Problem
from cpi_cl.server.store import OverQuota, Store, UploadRefused, dataset_charge, new_id, now

from tests.server_fixtures import Server, auth, make_token
from tests.test_live import OCTET, body, frames, geometry, is_problem
from tests.test_server_tus import TUS, meta

WAIT = 120.0  #: bound on every wait for another thread (never reached when correct)
QUOTA = 10 << 20  #: bytes per user of the in-process service
N_FRAMES = 16


class Gate:
    """Holds one thread at a point until the test lets it go."""

    def __init__(self) -> None:
        self.reached, self.go = threading.Event(), threading.Event()

    def pass_(self) -> None:
        self.reached.set()
        assert self.go.wait(WAIT), "the test never opened the gate"


class GatedStore(Store):
    """The real Store; a dataset of a user with a gate waits at the gate before it is added
    (for today's code: after the quota check, before the insert; with the fix: before the one
    transaction that checks and inserts)."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.gates: dict[str, Gate] = {}

    def add_dataset(self, d: dict, *args, **kwargs) -> None:
        gate = self.gates.pop(d["user"], None)
        if gate is not None:
            gate.pass_()
        return super().add_dataset(d, *args, **kwargs)


@pytest.fixture(scope="module")
def live(tmp_path_factory, rng_module) -> dict:
    """The real app and LiveManager in this process (its threads not started: no previews),
    a GatedStore as the app's store, and ``charge``: what one finished acquisition of
    ``N_FRAMES`` frames counts against the quota (measured by finishing one)."""
    data = tmp_path_factory.mktemp("live-quota") / "data"
    settings = Settings(data_dir=data, quota_bytes=QUOTA, min_free_bytes=0, engine="numpy")
    app = create_app(settings)
    app.state.store = GatedStore(settings.db_path)
    manager = LiveManager(app)
    manager.root.mkdir(mode=0o700, exist_ok=True)
    site = {"app": app, "store": app.state.store, "manager": manager, "rng": rng_module}
    acq = started(site, "calibration")
    manager.finish(acq)
    site["charge"] = dataset_charge(app.state.store.dataset(acq.id))
    assert 0 < 4 * site["charge"] < QUOTA
    return site


@pytest.fixture(scope="module")
def rng_module():
    seed = int(np.random.SeedSequence().entropy % (1 << 32))
    print(f"seed {seed}")
    return np.random.default_rng(seed)


def started(site: dict, user: str):
    """An acquisition of ``user`` with ``N_FRAMES`` frames pushed."""
    manager = site["manager"]
    acq = manager.create(Principal(user), LiveRequest(**geometry()))
    a, b = frames(site["rng"], N_FRAMES)
    assert acq.push(bytearray(body(a, b)), 0)["frames"] == N_FRAMES
    return acq


def reserve(store: Store, user: str, length: int) -> str:
    """An upload in progress of ``length`` bytes (it counts against the quota whole)."""
    upload = {"id": new_id(), "user": user, "filename": "g.npz", "kind": "gamma",
              "length": length, "metadata": "{}", "created": now(), "expires": now() + 3600}
    store.create_upload(upload, quota_bytes=QUOTA, min_free_bytes=0,
                        free_bytes=lambda: 1 << 50)
    return upload["id"]


def finish_in_thread(manager: LiveManager, acq) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def run() -> None:
        try:
            manager.finish(acq)
            out["ok"] = True
        except BaseException as exc:  # noqa: BLE001 - the test reads it
            out["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def used(store: Store, user: str) -> int:
    return store.user_bytes(user)


def assert_quota_problem(exc: BaseException | None) -> None:
    assert isinstance(exc, Problem), repr(exc)
    assert (exc.status, exc.kind) == (413, "quota-exceeded"), exc.body()
    assert "acquisition is kept" in exc.detail


def test_an_upload_registered_while_an_acquisition_finishes_cannot_overrun_the_quota(live):
    """The acquisition's check passes; before its insert, an upload whose uncompressed Gamma
    fits alone is registered. Each alone fits, both do not: exactly one must be refused (the
    acquisition, whose transaction now sees the upload). Today: both were stored."""
    store, manager, charge = live["store"], live["manager"], live["charge"]
    user = "bob"
    acq = started(live, user)
    up = reserve(store, user, 1000)  # a small compressed file...
    big = QUOTA - charge // 2  # ...holding a Gamma that leaves less room than the acquisition
    store.gates[user] = gate = Gate()
    t, out = finish_in_thread(manager, acq)
    try:
        assert gate.reached.wait(WAIT)
        outcome = store.register_upload(
            {"id": up, "user": user, "kind": "gamma", "filename": "g.npz", "path": "/x/g.npz",
             "source": "upload", "bytes": 1000, "sha256": None, "info": {"data_bytes": big},
             "created": now()}, QUOTA)
    finally:
        gate.go.set()
        t.join(WAIT)
    assert not t.is_alive()
    assert outcome == "registered"
    assert_quota_problem(out.get("error"))
    assert store.dataset(acq.id) is None and acq.state == "receiving"  # kept, to finish later
    assert not (Path(store.path).parent / "datasets" / acq.id).exists()
    assert used(store, user) == big <= QUOTA


def test_two_acquisitions_finishing_together_cannot_overrun_the_quota(live):
    """Room for one and a half acquisitions: the first passes its check and waits before its
    insert; the second finishes meanwhile. Exactly one of the two is stored."""
    store, manager, charge = live["store"], live["manager"], live["charge"]
    user = "carol"
    first, second = started(live, user), started(live, user)
    reserve(store, user, QUOTA - charge * 3 // 2)
    room = QUOTA - used(store, user)
    store.gates[user] = gate = Gate()
    t, out = finish_in_thread(manager, first)
    try:
        assert gate.reached.wait(WAIT)
        manager.finish(second)
    finally:
        gate.go.set()
        t.join(WAIT)
    assert not t.is_alive()
    assert_quota_problem(out.get("error"))
    assert store.dataset(second.id) is not None and store.dataset(first.id) is None
    assert first.state == "receiving" and second.state == "finished"
    assert used(store, user) <= QUOTA and room < 2 * charge


def test_add_dataset_within_quota_is_one_transaction(live):
    """The Store method itself: refused with nothing written when the charge (the larger of
    the file and its uncompressed Gamma) does not fit; without ``quota_bytes``, unchecked."""
    store = live["store"]
    row = {"id": new_id(), "user": "dave", "kind": "gamma", "filename": "g.h5", "path": "/x",
           "source": "upload", "bytes": 10, "sha256": None, "info": {"data_bytes": QUOTA + 1},
           "created": now()}
    with pytest.raises(OverQuota) as info:
        store.add_dataset(row, quota_bytes=QUOTA)
    assert (info.value.kind, info.value.used, info.value.charge) == ("quota-exceeded", 0,
                                                                     QUOTA + 1)
    assert store.dataset(row["id"]) is None
    store.add_dataset({**row, "info": {"data_bytes": QUOTA}}, quota_bytes=QUOTA)  # fits exactly
    assert used(store, "dave") == QUOTA


def test_a_live_acquisition_reserves_its_quota_against_uploads(tmp_path, rng_module):
    """Through a real ``cpi-cl serve``: an acquisition's dataset is counted from its creation,
    so an upload that would take that room is refused when it is created (413, naming the
    reservation; before, it was accepted and the acquisition got the 413 at finish); the
    acquisition finishes; an upload that fits beside it is accepted."""
    data = tmp_path / "data"
    tok = make_token(data, "erin")
    h = auth(tok)
    quota = 1 << 20
    with Server(data, "--quota-gib", str(quota / (1 << 30)), "--min-free-gib", "0",
                workers=0) as srv:
        r = requests.post(srv.url + "/live", json=geometry(), headers=h, timeout=60)
        assert r.status_code == 201, r.text
        acq = r.json()["id"]
        a, b = frames(rng_module, N_FRAMES)
        r = requests.post(f"{srv.url}/live/{acq}/frames", data=body(a, b),
                          headers={**h, **OCTET}, timeout=60)
        assert r.status_code in (200, 202), r.text
        r = requests.post(f"{srv.url}/uploads", timeout=60, headers={
            **TUS, **h, "Upload-Length": str(quota - 4096),
            "Upload-Metadata": meta(filename="g.npz")})
        doc = is_problem(r, 413, "quota-exceeded")
        assert "reserved by live acquisitions" in doc["detail"], doc
        r = requests.post(f"{srv.url}/live/{acq}/finish", headers=h, timeout=60)
        assert r.status_code == 200, r.text
        r = requests.get(f"{srv.url}/datasets/{acq}", headers=h, timeout=60)
        assert r.status_code == 200, r.text
        assert json.loads(r.text)["id"] == acq
        charge = json.loads(r.text).get("bytes")
        r = requests.post(f"{srv.url}/uploads", timeout=60, headers={
            **TUS, **h, "Upload-Length": "4096", "Upload-Metadata": meta(filename="s.npz")})
        assert r.status_code == 201, (r.text, charge)


def test_uploads_are_checked_beside_the_reservations(live):
    """The Store's checks with the live manager's reservation: creation and registration
    refuse what fits alone but not beside an acquisition still receiving frames."""
    store, manager, charge = live["store"], live["manager"], live["charge"]
    user = "frank"
    started(live, user)
    promised = manager.promised_bytes(user)
    assert promised >= charge
    row = {"id": new_id(), "user": user, "filename": "g.npz", "kind": "gamma",
           "length": QUOTA - promised + 1, "metadata": "{}", "created": now(),
           "expires": now() + 3600}
    with pytest.raises(UploadRefused) as info:
        store.create_upload(row, quota_bytes=QUOTA, min_free_bytes=0,
                            free_bytes=lambda: 1 << 50, promised_bytes=promised)
    assert info.value.kind == "quota-exceeded" and "reserved" in info.value.detail
    up = reserve(store, user, 1000)  # fits beside the reservation
    outcome = store.register_upload(
        {"id": up, "user": user, "kind": "gamma", "filename": "g.npz", "path": "/x/g.npz",
         "source": "upload", "bytes": 1000, "sha256": None,
         "info": {"data_bytes": QUOTA - promised + 1}, "created": now()}, QUOTA, promised)
    assert outcome == "over-quota"
    assert used(store, user) == 0
