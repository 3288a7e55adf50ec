"""Headless Chromium for the viewer: the browser test and the docs' screenshot.

Drives the system's Chromium (Debian's ``chromium`` and ``chromium-driver``
packages; ``scripts/setup.sh`` installs them where it can) through Selenium,
never a browser that Selenium or Playwright would download. WebGL runs in
software (SwiftShader), which is slow but draws the scene.

``python -m jaxbroncho.viewer.browser --out docs/img/viewer.png --keys iiiiii``
starts the viewer in this process (``--case``, ``--task``), presses the keys
in the page, waits for the last one's answer and saves a screenshot.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time

BROWSERS = ("chromium", "chromium-browser", "google-chrome")
FLAGS = ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu-sandbox",
         "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--hide-scrollbars")


class BrowserUnavailable(RuntimeError):
    """No headless Chromium can be driven here; the message says what is missing."""


def find_browser() -> tuple[str, str]:
    """(chromium, chromedriver) paths: ``$JAXBRONCHO_CHROMIUM`` and
    ``$JAXBRONCHO_CHROMEDRIVER``, else the first found on PATH."""
    browser = os.environ.get("JAXBRONCHO_CHROMIUM") or next(
        (p for p in map(shutil.which, BROWSERS) if p), None)
    driver = os.environ.get("JAXBRONCHO_CHROMEDRIVER") or shutil.which("chromedriver")
    if not browser:
        raise BrowserUnavailable("no Chromium found (apt-get install chromium chromium-driver, "
                                 "or set JAXBRONCHO_CHROMIUM)")
    if not driver:
        raise BrowserUnavailable("no chromedriver found (apt-get install chromium-driver, "
                                 "or set JAXBRONCHO_CHROMEDRIVER)")
    return browser, driver


def open_browser(width: int = 1280, height: int = 800):
    """A headless Selenium ``webdriver.Chrome`` on the system's Chromium."""
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        raise BrowserUnavailable("selenium is not installed (pip install selenium)") from None
    browser, driver = find_browser()
    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for flag in (*FLAGS, f"--window-size={width},{height}"):
        opts.add_argument(flag)
    try:
        return webdriver.Chrome(service=Service(executable_path=driver), options=opts)
    except Exception as err:  # selenium's errors have no common base worth naming
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise BrowserUnavailable(f"Chromium did not start: {first}") from None


def wait_for(predicate, timeout: float, what: str, poll: float = 0.05):
    """Poll ``predicate()`` until it is truthy; ``TimeoutError`` naming ``what``."""
    deadline = time.perf_counter() + timeout
    while True:
        out = predicate()
        if out:
            return out
        if time.perf_counter() > deadline:
            raise TimeoutError(f"waited {timeout:.0f} s for {what}")
        time.sleep(poll)


def find(driver, tag: str, test):
    """The first element of ``tag`` for which ``test(element)`` holds, or None. The page
    is React's: an element may be replaced while we read it, which counts as a miss."""
    from selenium.common.exceptions import StaleElementReferenceException

    for e in driver.find_elements("tag name", tag):
        try:
            if test(e):
                return e
        except StaleElementReferenceException:
            continue
    return None


def button(driver, label: str):
    """The page's button with this label, or None."""
    return find(driver, "button", lambda b: b.text.strip() == label)


def open_viewer(driver, url: str, timeout: float = 60.0) -> None:
    """Load the viewer page and wait until its controls are there."""
    from jaxbroncho.viewer.app import action_label

    driver.get(url)
    wait_for(lambda: button(driver, action_label(0)), timeout, "the viewer's buttons")
    close_notifications(driver)


def close_notifications(driver) -> None:
    """Dismiss viser's toasts (the software-WebGL notice covers the scene's corner)."""
    for b in driver.find_elements("css selector", "button[class*='Notification-close']"):
        try:
            b.click()
        except Exception:  # noqa: BLE001 - a toast that left by itself
            pass


def press(driver, key: str) -> None:
    """Type ``key`` into the page (not into a text field), as a person would."""
    from selenium.webdriver.common.action_chains import ActionChains

    driver.execute_script("if (document.activeElement) document.activeElement.blur();")
    ActionChains(driver).send_keys(key).perform()


def page_text(driver) -> str:
    """The page's visible text ('' while React replaces it)."""
    from selenium.common.exceptions import StaleElementReferenceException

    try:
        return driver.find_element("tag name", "body").text
    except StaleElementReferenceException:
        return ""


def press_and_wait(driver, app, key: str, timeout: float = 60.0) -> tuple[float, float]:
    """Press ``key`` and wait until the server has answered it and the page shows the
    answer (the status line); returns the seconds from the key to the server's answer
    and to the page's."""
    before = app.status
    t0 = time.perf_counter()
    press(driver, key)
    wait_for(lambda: app.status != before, timeout, f"the server to answer key {key!r}")
    served = time.perf_counter() - t0
    wait_for(lambda: app.status in page_text(driver), timeout,
             f"the page to show the answer to key {key!r}")
    return served, time.perf_counter() - t0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="default")
    ap.add_argument("--task", default="UL5")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keys", default="iiiiii", help="keys to press before the screenshot")
    ap.add_argument("--out", required=True, help="the screenshot (.png)")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=800)
    args = ap.parse_args(argv)
    from jaxbroncho.agents.pipeline import use_compilation_cache
    from jaxbroncho.airways import build_airway
    from jaxbroncho.env import BronchoEnv, EnvConfig
    from jaxbroncho.viewer.app import key_bindings, surface_mesh
    from jaxbroncho.viewer.server import start

    bad = sorted(set(args.keys) - set(key_bindings()))
    if bad:
        raise SystemExit(f"browser: keys {bad} are not bound; bound: {''.join(key_bindings())}")
    try:
        cfg = EnvConfig(case=args.case, task=args.task)
        driver = open_browser(args.width, args.height)
    except (ValueError, BrowserUnavailable) as err:
        raise SystemExit(f"browser: {err}") from None
    use_compilation_cache()
    airway = build_airway(cfg.case)
    wall = surface_mesh(airway, 4)
    env = BronchoEnv(cfg, airway=airway)
    opts = argparse.Namespace(seed=args.seed, host="127.0.0.1", port=0, mesh_factor=4,
                              recording="recording.npz")
    server, app = start(env, wall, opts)
    try:
        open_viewer(driver, f"http://127.0.0.1:{server.get_port()}/")
        for key in args.keys:
            press_and_wait(driver, app, key)
        time.sleep(2.0)  # let the software renderer draw the last frame
        close_notifications(driver)
        driver.save_screenshot(args.out)
        print(f"browser: {args.out} after {len(app.session.actions)} steps", file=sys.stderr)
    finally:
        driver.quit()
        server.stop()


if __name__ == "__main__":
    main()
