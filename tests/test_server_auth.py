"""Users and tokens: 20 concurrent submissions from several users all finish, and each user
sees only their own datasets and jobs (another user's ids answer 404); admins see all."""

from __future__ import annotations

import threading

import requests

from cpi_cl.clients.client import Client
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.stack import load_stack_npz
from tests.server_fixtures import (
    Server,
    assert_same_stack,
    auth,
    expected_plan,
    inputs,
    make_token,
    noise_dataset,
)

USERS = ("ana", "ben", "cyd", "dee")


def test_concurrent_users_are_isolated(tmp_path, rng):
    data = tmp_path / "data"
    tokens = {u: make_token(data, u) for u in USERS}
    admin = make_token(data, "boss", admin=True)
    with Server(data, workers=2) as srv:
        url = srv.url
        files = {u: noise_dataset(tmp_path, rng, 8, f"{u}.npz") for u in USERS}
        datasets = {u: Client(url, tokens[u]).upload(files[u][0], resume=False) for u in USERS}
        jobs: dict[str, list[tuple[str, list[float]]]] = {u: [] for u in USERS}
        errors: list[str] = []

        def submit(user: str, k: int) -> None:
            z = [190.0 + k / 4, 196.0] if k % 2 else [189.5, 193.0 + k / 10]
            r = requests.post(f"{url}/processes/refocus/execution", headers=auth(tokens[user]),
                              json=inputs(datasets[user], z, aperture=None, flip_b=""))
            if r.status_code != 201:
                errors.append(r.text)
            else:
                jobs[user].append((r.json()["jobID"], z))

        threads = [threading.Thread(target=submit, args=(USERS[k % 4], k)) for k in range(20)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors
        assert sum(len(v) for v in jobs.values()) == 20
        for user in USERS:
            c = Client(url, tokens[user])
            for job, _ in jobs[user]:
                assert c.wait(job, progress=False, timeout=240)["status"] == "successful"
            job, z = jobs[user][0]
            got = load_stack_npz(c.download(job, tmp_path / f"{user}-result.npz"))
            want = refocus_stack(files[user][1], expected_plan(z, aperture=None, flip_b=""),
                                 "opencl")
            assert_same_stack(got, want)
        for user in USERS:
            h = auth(tokens[user])
            listed = {j["jobID"] for j in requests.get(f"{url}/jobs", headers=h).json()["jobs"]}
            assert listed == {j for j, _ in jobs[user]}
            mine = {d["id"] for d in requests.get(f"{url}/datasets", headers=h).json()["datasets"]}
            assert mine == {datasets[user]}
            for other in USERS:
                if other == user:
                    continue
                oj = jobs[other][0][0]
                for path in (f"/jobs/{oj}", f"/jobs/{oj}/results", f"/jobs/{oj}/results/stack.npz",
                             f"/datasets/{datasets[other]}"):
                    r = requests.get(url + path, headers=h)
                    assert r.status_code == 404, (path, r.status_code)
                    assert r.headers["content-type"] == "application/problem+json"
                assert requests.delete(f"{url}/jobs/{oj}", headers=h).status_code == 404
                r = requests.post(f"{url}/processes/refocus/execution", headers=h,
                                  json=inputs(datasets[other], [190.0]))
                assert r.status_code == 404
        everything = requests.get(f"{url}/jobs", headers=auth(admin),
                                  params={"limit": 100}).json()["jobs"]
        assert len(everything) == 20
        assert len(requests.get(f"{url}/jobs", headers=auth(tokens["ana"]),
                                params={"status": "successful", "limit": 2}).json()["jobs"]) == 2
        assert requests.get(f"{url}/admin/workers", headers=auth(tokens["ana"])).status_code \
            == 403


def test_missing_and_wrong_tokens_answer_401(tmp_path):
    data = tmp_path / "data"
    tok = make_token(data, "zed")
    with Server(data, workers=0) as srv:
        for headers in ({}, {"Authorization": "Basic abc"}, {"Authorization": "Bearer nope"},
                        {"Authorization": f"Bearer {tok[:-2]}xx"}):
            r = requests.get(f"{srv.url}/jobs", headers=headers)
            assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer")
            assert r.json()["type"].endswith("unauthorized")
        assert requests.get(f"{srv.url}/jobs", headers=auth(tok)).json()["jobs"] == []


def test_no_auth_mode_serves_the_laptop_user(tmp_path):
    with Server(tmp_path / "data", "--no-auth", workers=0) as srv:
        r = requests.get(f"{srv.url}/jobs")
        assert r.status_code == 200 and r.json()["jobs"] == []
        assert requests.get(f"{srv.url}/admin/workers").status_code == 200
