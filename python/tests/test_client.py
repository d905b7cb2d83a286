"""metahrl.Client against a real coordinator (the release binary) on 127.0.0.1:0: submit a
skills-only job at toy size, watch it to the end, read its results, list, and the errors."""

import os
import re
import subprocess
import time

import pytest

import metahrl

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BINARY = os.path.join(ROOT, "target", "release", "metahrl")
TOKEN = "python-client-test"

TOY_SKILL_JOB = {
    "name": "python-client",
    "seed": 3,
    "stages": ["skills"],
    "skills": ["+x"],
    "variants": ["second_order"],
    # examples/tiny.json's budget (the API wants every field), its skill stage alone.
    "budget": {"meta_iterations": 2, "meta_batch": 2, "k": 1, "k_prime": 1, "episode_length": 50,
               "inner_steps": 1, "inner_lr": 0.1, "pretrain_iterations": 0, "pretrain_episodes_per_update": 2,
               "meta_test_updates": 2, "meta_test_lr": 0.01, "meta_test_episodes_per_update": 1,
               "meta_test_eval_episodes": 4, "master_iterations": 2, "master_episodes_per_update": 2,
               "skill_horizon": 50, "maze_episode_length": 200, "eval_episodes": 4, "checkpoint_every": 1},
}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("coordinator")
    log = open(data / "coordinator.log", "w+")
    proc = subprocess.Popen([BINARY, "coordinator", "--listen", "127.0.0.1:0", "--data-dir", str(data / "data"),
                             "--token", TOKEN, "--threads", "1"], stdout=log, stderr=subprocess.STDOUT)
    try:
        addr = None
        deadline = time.monotonic() + 60
        while addr is None and time.monotonic() < deadline:
            assert proc.poll() is None, "the coordinator exited"
            log.seek(0)
            m = re.search(r"addr=(127\.0\.0\.1:\d+).*coordinator listening|coordinator listening.*addr=(127\.0\.0\.1:\d+)",
                          re.sub(r"\x1b\[[0-9;]*m", "", log.read()))
            if m:
                addr = m.group(1) or m.group(2)
            else:
                time.sleep(0.1)
        assert addr, "the coordinator did not say where it listens"
        yield addr
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        log.close()


def test_submit_watch_results_list(server):
    with metahrl.Client(server, TOKEN) as c:
        job = c.submit(TOY_SKILL_JOB)
        job_id = job["job_id"]
        assert job["status"] in ("queued", "running")
        progress = list(c.watch(job_id))
        assert progress and progress[-1]["status"] == "succeeded", progress[-1:]
        assert any(p["stage"] == "skills" for p in progress)
        results = c.results(job_id)
        assert results["status"] == "succeeded" and results["job_id"] == job_id
        assert [j["job_id"] for j in c.list()] == [job_id]
        assert c.get(job_id)["spec"]["skills"] == ["+x"]


def test_bad_spec_names_the_field(server):
    with metahrl.Client(server, TOKEN) as c:
        bad = dict(TOY_SKILL_JOB, budget=dict(TOY_SKILL_JOB["budget"], episode_length=-5))
        with pytest.raises(ValueError, match="episode_length"):
            c.submit(bad)
        with pytest.raises(ValueError, match="no_such_field"):
            c.submit(dict(TOY_SKILL_JOB, no_such_field=1))
        with pytest.raises(KeyError):
            c.results("no-such-job")


def test_wrong_token_is_refused(server):
    with metahrl.Client(server, "wrong") as c:
        with pytest.raises(PermissionError):
            c.list()
