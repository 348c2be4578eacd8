"""Shared fixtures: a headless Chromium (Debian's ``chromium`` package) driven by Selenium."""

import os
import shutil
import socket

import pytest

# the system browser and its driver (Debian: apt-get install chromium chromium-driver);
# never a browser download
_BROWSERS = ("chromium", "chromium-browser")
_DRIVERS = ("chromedriver",)


def _which(names):
    for n in names:
        path = shutil.which(n) or (f"/usr/bin/{n}" if os.path.exists(f"/usr/bin/{n}") else None)
        if path:
            return path
    return None


def chromium_or_skip():
    """``(browser, driver)`` executables, or skip the test saying what is missing."""
    pytest.importorskip("selenium", reason="selenium is not installed (pip install -e .[test])")
    browser, driver = _which(_BROWSERS), _which(_DRIVERS)
    if browser is None or driver is None:
        msg = ("Debian's chromium and chromium-driver are not installed (apt-get install -y "
               "chromium chromium-driver; .ci/run does)")
        if os.environ.get("CI"):
            pytest.fail(msg)  # CI installs them: a missing browser there is a failure
        pytest.skip(msg)
    return browser, driver


def free_port() -> int:
    """A free TCP port on the loopback interface."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def chromium():
    """A headless Chromium WebDriver that records the browser console (level ALL).

    The software renderer (SwiftShader) gives WebGL without a GPU, for rerun's web viewer.
    """
    browser, driver = chromium_or_skip()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                "--window-size=1400,1000", "--enable-unsafe-swiftshader",
                "--use-angle=swiftshader", "--ignore-gpu-blocklist",
                "--allow-file-access-from-files", "--no-first-run"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(service=Service(driver), options=opts)
    drv.set_page_load_timeout(60)
    try:
        yield drv
    finally:
        drv.quit()
