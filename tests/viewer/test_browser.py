"""The viewer in a real browser: headless Chromium (Debian's package, through Selenium)
opens the page, a key press takes an action on the server and the page shows it.

Skips, saying why, where no Chromium and chromedriver are installed (scripts/setup.sh
installs them with apt where it runs as root). JAXBRONCHO_SCREENSHOT=path keeps the
screenshot.
"""

import os
import shutil

import numpy as np
import pytest

from jaxbroncho.viewer.app import action_label
from jaxbroncho.viewer.browser import (
    BrowserUnavailable,
    button,
    find,
    open_browser,
    open_viewer,
    page_text,
    press,
    press_and_wait,
    wait_for,
)


@pytest.fixture(scope="module")
def driver():
    try:
        d = open_browser(960, 600)
    except BrowserUnavailable as err:
        pytest.skip(f"no headless browser: {err}")
    yield d
    d.quit()


def test_a_key_in_the_page_drives_the_robot(driver, app, server, tmp_path):
    s = app.session
    open_viewer(driver, f"http://127.0.0.1:{server.get_port()}/")
    insertion = float(s.state.pipeline_state.robot.actuation.insertion)
    tip = np.asarray(s.state.pipeline_state.robot.nodes[-1])

    press_and_wait(driver, app, "i")  # sheath insert (the page may still be drawing)
    assert s.actions == [0]
    assert float(s.state.pipeline_state.robot.actuation.insertion) > insertion + 2e-3
    assert np.linalg.norm(np.asarray(s.state.pipeline_state.robot.nodes[-1]) - tip) > 1e-3
    served, shown = press_and_wait(driver, app, "L")  # Shift: the endoscope's bend x +
    print(f"key to server {1e3 * served:.0f} ms, to page {1e3 * shown:.0f} ms")
    assert s.actions == [0, 8]
    press_and_wait(driver, app, "z")  # undo
    assert s.actions == [0]
    assert "generation" in page_text(driver) and "F max" in page_text(driver)

    # A key typed into a text field is text, not an action.
    field = find(driver, "input", lambda e: e.get_attribute("value") == app.file_input.value)
    field.click()
    field.send_keys("i")
    wait_for(lambda: app.file_input.value.endswith("i"), 60, "the typed text")
    assert s.actions == [0]
    press(driver, "k")  # out of the field again: sheath retract
    wait_for(lambda: s.actions == [0, 1], 60, "the retract key")
    assert button(driver, action_label(11)) is not None

    shot = tmp_path / "viewer.png"
    driver.save_screenshot(str(shot))
    import imageio.v3 as iio

    if os.environ.get("JAXBRONCHO_SCREENSHOT"):
        shutil.copy(shot, os.environ["JAXBRONCHO_SCREENSHOT"])
    img = iio.imread(shot)[..., :3].astype(int)
    assert img.shape[1] == 960
    # The scene is drawn: left of the GUI panel, the wall tints the white page and the
    # sheath's blue is there.
    scene = img[:, : int(0.7 * img.shape[1])]
    tinted = np.mean(np.abs(scene - 255).sum(-1) > 30)
    blue = np.sum((scene[..., 2] > scene[..., 0] + 80) & (scene[..., 2] > 150))
    assert tinted > 0.01 and blue > 20, (tinted, blue)
