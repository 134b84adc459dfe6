"""Analyses in worker processes: the same answers as in the API process, errors that survive the
trip, the configured nice value, and a worker that dies failing only its own request."""

from __future__ import annotations

import asyncio
import os
import pickle
import signal
import time

import pytest
from threadpoolctl import threadpool_limits

from service import errors
from service.api.analysis_workers import AnalysisWorkers
from service.config import ServiceConfig
from tests.fake_mount import FakeMount
from tests.service_harness import FakeMountService

TOKEN = "analysis-workers-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}", "content-type": "text/csv"}
CSV = "l_deg,b_deg,dl_arcsec,db_arcsec\n" + "".join(
    f"{(i * 37) % 160 - 80},{(i * 23) % 140 - 70},{(i % 7) - 3 + 0.1 * i},{(i % 5) - 2}\n" for i in range(40))


def serve(tmp_path, name: str, **api):
    data = {"site": {"latitude_deg": 40.0, "longitude_deg": 10.0, "dut1_s": 0.0},
            "data_dir": str(tmp_path / name), "limits": {"solar_filter": True}, "api": api}
    return FakeMountService(ServiceConfig.model_validate(data), FakeMount(), token=TOKEN)


def _wait_gone(pid: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"process {pid} is still there")
        time.sleep(0.01)


def _die() -> None:
    """A job that kills the worker running it (as the kernel's out-of-memory killer would)."""
    os.kill(os.getpid(), signal.SIGKILL)


def _singular() -> None:
    raise errors.RankDeficientError("the terms IA and CA cannot be told apart", ["IA", "CA"])


def test_fit_suggest_and_diagnose_answer_from_a_worker_process_as_they_do_in_the_api_process(tmp_path):
    worker, inline = serve(tmp_path, "worker", analysis_nice=7), serve(tmp_path, "inline", analysis_workers=0)
    try:
        for path in ("/fit?preset=basic", "/suggest?preset=basic", "/diagnose?preset=basic"):
            a = worker.http.post(path, content=CSV, headers=AUTH)
            # The inline service runs in this process: with the linear algebra library on as many
            # threads as `xymount serve` gives its own process (api.analysis_blas_threads, as the
            # workers have), since how a product is split between threads changes its last bits.
            with threadpool_limits(limits=inline.app.state.config.api.analysis_blas_threads, user_api="blas"):
                b = inline.http.post(path, content=CSV, headers=AUTH)
            assert a.status_code == b.status_code == 200, (path, a.text, b.text)
            assert a.headers["content-type"] == "application/json"
            if path.startswith("/diagnose"):  # the plot URLs name each service's own port
                a_body, b_body = a.json(), b.json()
                assert [u.rsplit("/", 2)[1:] for u in a_body.pop("plots")] == \
                       [u.rsplit("/", 2)[1:] for u in b_body.pop("plots")]
                assert a_body == b_body
                plot = a.json()["plots"][0]
                assert worker.root.get(plot.removeprefix(worker.url)).headers["content-type"] == "image/png"
            else:
                assert a.json() == b.json(), path
        pools = worker.app.state.analysis
        pids = pools.worker_pids()
        assert pids and os.getpid() not in pids
        for pid in pids:  # the configured nice value, and never below this process's
            assert os.getpriority(os.PRIO_PROCESS, pid) == max(7, os.getpriority(os.PRIO_PROCESS, 0))
        assert inline.app.state.analysis.worker_pids() == []
    finally:
        worker.close()
        inline.close()
    for pid in pids:  # the API's shutdown stops its workers
        _wait_gone(pid)


def test_input_errors_from_a_worker_are_the_same_answers(tmp_path):
    worker, inline = serve(tmp_path, "worker"), serve(tmp_path, "inline", analysis_workers=0)
    few = "l_deg,b_deg,dl_arcsec,db_arcsec\n10,20,1,2\n30,40,2,1\n"
    try:
        for path in ("/fit?terms=IA,IE,CA,NPAE,AN,AW", "/fit?terms=IA,IA2"):
            a = worker.http.post(path, content=few if "NPAE" in path else CSV, headers=AUTH)
            b = inline.http.post(path, content=few if "NPAE" in path else CSV, headers=AUTH)
            assert a.status_code == b.status_code and a.status_code in (400, 422), (a.text, b.text)
            assert a.json() == b.json()
    finally:
        worker.close()
        inline.close()


def test_a_worker_killed_between_requests_is_replaced_for_the_next_one(tmp_path):
    svc = serve(tmp_path, "data")
    try:
        assert svc.http.post("/fit?preset=basic", content=CSV, headers=AUTH).status_code == 200
        (pid,) = svc.app.state.analysis.worker_pids()
        os.kill(pid, signal.SIGKILL)
        _wait_gone(pid)
        r = svc.http.post("/fit?preset=basic", content=CSV, headers=AUTH)
        assert r.status_code == 200, r.text
        assert svc.app.state.analysis.worker_pids() not in ([], [pid])
        assert svc.http.post("/stop", headers=AUTH).status_code == 200  # the service is whole
    finally:
        svc.close()


def test_a_worker_that_dies_during_a_job_fails_that_job_with_a_clear_error_and_the_next_one_works():
    async def main():
        pool = AnalysisWorkers(workers=1, nice=0)
        try:
            with pytest.raises(errors.AnalysisWorkerError, match="stopped while it ran this request"):
                await pool.run(_die)
            assert pool.restarts == 1
            pid = await pool.run(os.getpid)
            assert pid != os.getpid() and pool.worker_pids() == [pid]
            with pytest.raises(errors.RankDeficientError) as raised:  # an error raised on purpose
                await pool.run(_singular)
            assert raised.value.terms == ["IA", "CA"] and pool.restarts == 1
        finally:
            await pool.close()
        with pytest.raises(errors.AnalysisWorkerError, match="shutting down"):
            await pool.run(os.getpid)
    asyncio.run(main())


def test_a_lost_worker_is_answered_503():
    from service.api.guard import error_kind, status_for

    exc = errors.AnalysisWorkerError("the analysis worker process stopped")
    assert status_for(exc) == 503 and error_kind(exc) == "analysis_worker_error"


@pytest.mark.parametrize("error", [
    errors.ObservationFileError("run.dat", 12, "the azimuth is not a number"),
    errors.RankDeficientError("singular", ["IA", "CA"]),
    errors.DeviceFaultError("drive fault", code=7),
    errors.WorseModelError("worse", 3.5, 2.0),
    errors.RequestTooLargeError("too large", 1024),
    errors.BusyError("busy", 5.0),
    errors.AuditError("full", full=True),
    errors.NotFoundError("there is no model 3"),
    errors.TooFewPointsError("2 points"),
])
def test_every_project_error_survives_pickling_whole(error):
    copy = pickle.loads(pickle.dumps(error))
    assert type(copy) is type(error) and str(copy) == str(error) and copy.args == error.args
    assert copy.__dict__ == error.__dict__


@pytest.mark.parametrize("api, ok", [({"analysis_workers": 0}, True), ({"analysis_workers": 65}, False),
                                     ({"analysis_nice": 19}, True), ({"analysis_nice": 20}, False),
                                     ({"analysis_nice": -1}, False), ({"analysis_workers": "two"}, False)])
def test_the_worker_settings_are_bounded(api, ok):
    data = {"site": {"latitude_deg": 40.0, "longitude_deg": 10.0}, "api": api}
    if ok:
        ServiceConfig.model_validate(data)
    else:
        with pytest.raises(ValueError):
            ServiceConfig.model_validate(data)


def _affinity() -> list[int]:
    return sorted(os.sched_getaffinity(0))


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs a Linux machine with two or more CPUs")
def test_workers_keep_off_the_controllers_cpu_by_default(tmp_path):
    from service.control.scheduling import analysis_cpus, controller_cpu

    config = ServiceConfig.model_validate({"site": {"latitude_deg": 40.0, "longitude_deg": 10.0},
                                           "data_dir": str(tmp_path)})
    cpus = analysis_cpus(config.api.analysis_cpus, config.cycle.cpu)
    assert cpus == set(os.sched_getaffinity(0)) - {controller_cpu(config.cycle.cpu)} and cpus

    async def main():
        pool = AnalysisWorkers(workers=1, cpus=cpus)
        try:
            assert await pool.run(_affinity) == sorted(cpus)
        finally:
            await pool.close()
        pool = AnalysisWorkers(workers=1, cpus=None)  # api.analysis_cpus: none
        try:
            assert await pool.run(_affinity) == sorted(os.sched_getaffinity(0))
        finally:
            await pool.close()
    asyncio.run(main())
