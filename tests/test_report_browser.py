"""index.html in a real browser: Debian's Chromium, headless, driven by Selenium through the system's
chromedriver (no browser download). The report is made from a small real run; the test checks that the
page logs no console errors, that the tables have the right rows, that a filter narrows the episode
list to the right count, that an episode's pictures load, and reads its own screenshot back as an image."""
from __future__ import annotations

import io
import shutil
from pathlib import Path

import pytest

from benchmark.cli import main

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER),
                                reason="needs Debian's chromium and chromium-driver (apt-get install chromium "
                                       "chromium-driver; .ci/run installs them)")


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("browser")
    run = root / "runs" / "noisy"
    assert main(["run", "--policy", "noisy-oracle", "--policy-arg", "sigma_mm=3", "--families", "corner,half",
                 "--splits", "seen,unseen-tasks", "--instances", "1", "--mode", "picker", "--record", "1",
                 "--workers", "1", "--quiet", "--out", str(run)]) == 0
    assert main(["report", str(run), "--out", str(root / "report")]) == 0
    return root / "report"


@pytest.fixture(scope="module")
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1280,2000",
                     "--allow-file-access-from-files"):
        options.add_argument(argument)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    yield driver
    driver.quit()


def test_the_report_page_works_in_chromium(report: Path, browser, tmp_path: Path) -> None:
    from PIL import Image
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait

    browser.get((report / "index.html").as_uri())
    errors = [entry for entry in browser.get_log("browser") if entry["level"] == "SEVERE"]
    assert not errors, errors

    # Table II: one block per split that ran, a row per run in each.
    titles = [h.text for h in browser.find_elements(By.TAG_NAME, "h3")]
    assert "Table II: success rate (seen instructions), %" in titles
    assert "Table II: success rate (unseen tasks), %" in titles
    block = browser.find_element(By.XPATH, "//h3[.='Table II: success rate (seen instructions), %']"
                                           "/following-sibling::table[1]")
    rows = block.find_elements(By.CSS_SELECTOR, "tbody tr")
    assert len(rows) == 1 and rows[0].text.startswith("noisy-oracle sigma_mm=3")
    assert rows[0].find_elements(By.CSS_SELECTOR, "td[title]")   # the interval on hover

    # The browser: four episodes; the family filter leaves the two half folds.
    count = browser.find_element(By.ID, "episode-count")
    assert count.text == "4 of 4 episodes"
    Select(browser.find_element(By.ID, "filter-family")).select_by_value("half")
    assert count.text == "2 of 4 episodes"
    assert len(browser.find_elements(By.CSS_SELECTOR, "details.episode")) == 2
    Select(browser.find_element(By.ID, "filter-family")).select_by_value("")

    # Open the first episode: its pictures load (and the recorded GIF of the first episode).
    episode = browser.find_elements(By.CSS_SELECTOR, "details.episode")[0]
    episode.find_element(By.TAG_NAME, "summary").click()
    # The page draws an episode's moves on its (asynchronous) toggle event: wait for them.
    WebDriverWait(browser, 10).until(lambda _: len(episode.find_elements(By.TAG_NAME, "img")) >= 3)
    images = episode.find_elements(By.TAG_NAME, "img")
    for image in images:
        browser.execute_script("arguments[0].scrollIntoView();", image)
    browser.execute_script("return Promise.all([...document.images].filter(i => !i.complete)"
                           ".map(i => new Promise(r => { i.onload = i.onerror = r; })));")
    widths = [browser.execute_script("return arguments[0].naturalWidth;", image) for image in images]
    assert all(w > 0 for w in widths), widths
    assert any(i.get_attribute("src").endswith(".gif") for i in images)
    # Each move says, in words, which part of the cloth its hands took (the noisy oracle: the named corner).
    texts = [t.text for t in episode.find_elements(By.CSS_SELECTOR, ".move .text")]
    policy_moves = [t for t in texts if "(policy)" in t]
    assert policy_moves and all("grasped nearest" in t for t in policy_moves), texts

    shot = tmp_path / "report.png"
    browser.save_screenshot(str(shot))
    picture = Image.open(io.BytesIO(shot.read_bytes()))
    assert picture.size[0] >= 1000 and len(picture.convert("L").getcolors(1 << 16) or ()) > 10   # not a blank page
