"""The calibration page in a real browser: a short run on the simulated mount, to the end.

The simulated clock runs 10 times faster than real time (test_calibration_e2e.py runs it faster),
on today's sky (the test counts stars, whichever are chosen).  From the page: start a run of 12
stars, see the progress and the stars appear on the sky chart as they are observed, cancel it and
resume it, let it finish, then open its observations in the workbench.
"""

from __future__ import annotations

import pytest

from tests.browser import SERVICE_SECTIONS, PageWatch, launched_browser
from tests.service_harness import FIXED_SKY_UTC_UNIX_S, TOKEN, RunningService

pytestmark = pytest.mark.slow

SPEED = 10.0  # fast, yet slow enough (about 2 s a star) to cancel a run half-way
N_STARS = 12  # more points than the 10 terms of basic


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    with RunningService(tmp_path_factory.mktemp("web-calibration"), speed=SPEED, sky_utc_unix_s=FIXED_SKY_UTC_UNIX_S,
                        **SERVICE_SECTIONS) as service:
        yield service


@pytest.fixture(scope="module")
def browser():
    with launched_browser() as b:
        yield b


def observed_on_chart(page) -> int:
    """How many stars the sky chart draws as observed (the points of its 'stars-observed' trace)."""
    return page.evaluate("""() => {
        const d = document.getElementById('sky').data || [];
        const t = d.find((tr) => tr.name === 'stars-observed');
        return t ? t.x.length : 0; }""")


def test_a_short_run_from_the_page_to_the_end(svc, browser):
    watch = PageWatch(browser, token=TOKEN)
    page = watch.page
    try:
        page.goto(svc.url + "/calibration")
        page.wait_for_function("document.querySelector('[data-testid=link-badge]').textContent === 'live'")
        page.get_by_test_id("run-stars").fill(str(N_STARS))
        page.get_by_test_id("run-min-elevation").fill("25")
        page.get_by_test_id("run-start").click()
        page.wait_for_function("document.querySelector('[data-testid=run-state]').textContent === 'running'")
        runs = svc.get("/calibration/runs").json()
        assert len(runs) == 1 and runs[0]["progress"]["total"] == N_STARS
        run_id = runs[0]["id"]
        plan = svc.get(f"/calibration/runs/{run_id}").json()
        assert min(s["planned"]["el_deg"] for s in plan["stars"]) >= 25.0
        # All the planned stars are on the chart at once; the current one is named.
        page.wait_for_function("document.querySelector('[data-testid=run-current]').textContent !== '—'")
        # Pushed progress: the first star observed appears on the chart.
        page.wait_for_function("Number(document.querySelector('[data-testid=run-progress]').dataset.value) > 0",
                               timeout=60_000)
        page.wait_for_function("""() => { const d = document.getElementById('sky').data || [];
                                          const t = d.find((tr) => tr.name === 'stars-observed');
                                          return t && t.x.length >= 1; }""", timeout=60_000)

        page.get_by_test_id("run-cancel").click()
        page.wait_for_function("document.querySelector('[data-testid=run-state]').textContent === 'cancelled'")
        assert svc.get(f"/calibration/runs/{run_id}").json()["state"] == "cancelled"
        done_at_cancel = svc.get(f"/calibration/runs/{run_id}").json()["progress"]["done"]
        assert done_at_cancel < N_STARS

        page.get_by_test_id("run-resume").click()
        page.wait_for_function("document.querySelector('[data-testid=run-state]').textContent === 'running'")
        page.wait_for_function("document.querySelector('[data-testid=run-eta]').textContent.startsWith('about')",
                               timeout=60_000)
        page.wait_for_function("document.querySelector('[data-testid=run-state]').textContent === 'done'",
                               timeout=180_000)
        run = svc.get(f"/calibration/runs/{run_id}").json()
        assert run["state"] == "done" and run["progress"]["done"] == N_STARS
        assert page.get_by_test_id("run-done").text_content().startswith(f"{N_STARS} of {N_STARS}")
        page.wait_for_function(f"""() => {{ const d = document.getElementById('sky').data || [];
                                          const t = d.find((tr) => tr.name === 'stars-observed');
                                          return t && t.x.length === {run['progress']['observed']}; }}""")
        assert observed_on_chart(page) == run["progress"]["observed"] >= N_STARS - 2

        # Straight into the workbench with the run's data.
        page.get_by_test_id("run-workbench").click()
        page.wait_for_url(f"**/workbench?run={run_id}")
        page.wait_for_function("document.querySelector('[data-testid=psd]').textContent !== '—'")
        fit = svc.post(f"/calibration/runs/{run_id}/fit", {}).json()
        assert float(page.get_by_test_id("psd").text_content()) == pytest.approx(fit["stats"]["psd_arcsec"], abs=0.0005)
        assert f"calibration run {run_id}" in page.get_by_test_id("source").text_content()
        watch.assert_clean()
    finally:
        watch.close()


def test_a_manual_run_confirmed_and_skipped_from_the_page(svc, browser):
    """Manual mode: the operator centres each star and says so (or skips it) from the page."""
    watch = PageWatch(browser, token=TOKEN)
    page = watch.page
    try:
        page.goto(svc.url + "/calibration")
        page.wait_for_function("document.querySelector('[data-testid=link-badge]').textContent === 'live'")
        page.get_by_test_id("run-stars").fill("3")
        page.get_by_test_id("run-mode").select_option("manual")
        page.get_by_test_id("run-start").click()
        page.wait_for_function("document.querySelector('[data-testid=run-state]').textContent === 'running'")
        run_id = max(r["id"] for r in svc.get("/calibration/runs").json())
        for action in ("run-confirm", "run-skip", "run-confirm"):
            page.get_by_test_id(action).wait_for(state="visible", timeout=90_000)
            before = svc.get(f"/calibration/runs/{run_id}").json()["progress"]["done"]
            page.get_by_test_id(action).click()
            page.wait_for_function(
                f"document.querySelector('[data-testid=run-done]').textContent.startsWith('{before + 1} of 3')",
                timeout=60_000)
        page.wait_for_function("document.querySelector('[data-testid=run-state]').textContent === 'done'",
                               timeout=60_000)
        run = svc.get(f"/calibration/runs/{run_id}").json()
        assert [s["status"] for s in run["stars"]] == ["observed", "skipped", "observed"]
        assert run["stars"][1]["reason"] == "skipped from the web page"
        watch.assert_clean()
    finally:
        watch.close()
