"""The dashboard as a person sees it: ``classroom serve --http`` on loopback, a few toy
students, and the pages in headless Chromium (Debian's ``chromium`` and
``chromium-driver``, driven by Selenium; nothing is downloaded). It checks that the
points, ellipses, curves and bars are drawn (in the SVG, not only in the data), that a
new report shows without a reload, and saves a screenshot of each page (to
``$DASHBOARD_SCREENSHOTS`` when set, e.g. ``docs/images`` to renew the README's).

Skipped when no browser is installed, except under CI (``CI=true``), where it fails:
``.ci/run`` installs the browser.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from teacher_service.client import TeacherClient
from tests.teacher_service.conftest import handmade_prior
from tests.teacher_service.dashboard_support import HIGH, LOW, NAMES, REWARDS, drive, toy

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
TOKEN = "browser-test-token"


def _browser_or_skip() -> Any:
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not Path(p).exists()]
    try:
        from selenium import webdriver
    except ImportError:
        missing.append("the selenium package")
        webdriver = None
    if missing:
        why = f"needs {', '.join(missing)} (apt-get install chromium chromium-driver)"
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI must run the browser test: {why}")
        pytest.skip(why)
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    profile = tempfile.mkdtemp(prefix="classroom-chromium-")
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--disable-dev-shm-usage",
        f"--user-data-dir={profile}",
        "--window-size=1280,1250",
    ):
        options.add_argument(flag)
    driver = webdriver.Chrome(options=options, service=Service(CHROMEDRIVER))
    driver.set_page_load_timeout(30)
    driver.profile = profile
    return driver


@pytest.fixture
def browser() -> Iterator[Any]:
    driver = _browser_or_skip()
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(driver.profile, ignore_errors=True)


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[tuple[str, TeacherClient]]:
    """``classroom serve --http`` with a token, and a client of it."""
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN)
    command = [sys.executable, "-m", "orchestration.cli", "serve", "--address", "127.0.0.1:0"]
    options = ["--http", "127.0.0.1:0", "--token-file", str(token_file), "--refit-workers", "0"]
    process = subprocess.Popen(
        [*command, "--db", str(tmp_path / "t.db"), *options],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert process.stdout is not None
    address = process.stdout.readline().split()[2]
    url = process.stdout.readline().split()[2]
    assert url.startswith("http://127.0.0.1:"), url
    client = TeacherClient(address, token=TOKEN, timeout=30)
    try:
        yield url, client
    finally:
        client.close()
        process.terminate()
        process.communicate(timeout=30)


def _wait(driver: Any, script: str, timeout: float = 20.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = driver.execute_script(script)
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"not within {timeout} s: {script}")


def _shoot(driver: Any, tmp_path: Path, name: str) -> None:
    path = tmp_path / f"{name}.png"
    driver.save_screenshot(str(path))
    assert path.stat().st_size > 10_000
    folder = os.environ.get("DASHBOARD_SCREENSHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(folder) / path.name)


def test_pages_draw_and_update_live_in_chromium(
    browser: Any, serve: tuple[str, TeacherClient], tmp_path: Path
) -> None:
    url, client = serve
    client.create_classroom("toy", LOW, HIGH, NAMES, REWARDS)
    client.add_student("toy", "alp-gmm.s0", "alp-gmm", seed=1, hyperparameters={"fit_rate": 50})
    client.add_student("toy", "random.s0", "random", seed=2)
    drive(client, "toy", "alp-gmm.s0", toy(), 220)
    # A prior of three entries (a toy first run this short has no Gaussian above delta_LP).
    prior = handmade_prior([0.1, 0.2, 0.9])
    client.add_student("toy", "again-r.s0", "again-r", seed=3, prior=prior)
    drive(client, "toy", "again-r.s0", toy(4), 120)
    drive(client, "toy", "random.s0", toy(5), 60)

    # Without the token: the login form (401), then the token in its field.
    browser.get(url)
    assert "Token needed" in browser.title
    assert all("status of 401" in e["message"] for e in browser.get_log("browser"))
    browser.find_element("name", "token").send_keys(TOKEN)
    browser.find_element("css selector", "form button").click()
    rows = _wait(browser, "return document.querySelectorAll('#part-classrooms tr.student').length")
    assert rows == 3
    assert "alp-gmm (seed 1)" in browser.find_element("id", "part-classrooms").text
    _shoot(browser, tmp_path, "dashboard-classrooms")

    browser.get(url + "students/toy/alp-gmm.s0")
    drawn = _wait(
        browser,
        """const t = document.getElementById('part-tasks');
        const points = t.querySelectorAll('.scatterlayer .trace:first-child .point').length;
        const ellipses = t.querySelectorAll('.shapelayer path').length;
        const curve = document.querySelectorAll('#part-returns .scatterlayer .js-line').length;
        const slider = document.querySelectorAll('#part-history .slider-container').length;
        return points && ellipses && curve && slider ? [points, ellipses, curve,
            t.layout.shapes.length] : null;""",
    )
    points, ellipses, curve, shapes = drawn
    assert points == 220 and ellipses >= shapes >= 2 and curve >= 1
    before = int(browser.find_element("id", "episodes").text)
    browser.execute_script("window.noReload = 'still here';")
    drive(client, "toy", "alp-gmm.s0", toy(6), 40)
    _wait(browser, f"return document.getElementById('episodes').textContent === '{before + 40}'")
    assert browser.execute_script("return window.noReload") == "still here"
    assert browser.execute_script("return performance.getEntriesByType('navigation').length") == 1
    points = "#part-tasks .scatterlayer .trace:first-child .point"
    _wait(browser, f"return document.querySelectorAll('{points}').length === 260")
    _shoot(browser, tmp_path, "dashboard-student")

    browser.get(url + "students/toy/again-r.s0")
    bars = _wait(browser, "return document.querySelectorAll('#part-inlist .bars .point').length")
    in_length = client.curriculum("toy", "again-r.s0").state.in_length
    assert bars == in_length == 3
    assert _wait(browser, "return document.querySelectorAll('#part-tasks .shapelayer path').length")
    _shoot(browser, tmp_path, "dashboard-in-list")
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors
