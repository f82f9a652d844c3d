"""The HTML viewer in headless Chromium: what it draws matches the store as of each revision, layer toggles, the
revision slider (real key events), hover details, no JS errors and no network references."""
from __future__ import annotations

import json
import re
import shutil

import pytest

from graph_store import open_store
from urbansg.viz.scene_data import scene_as_of
from urbansg.viz.viewer import write_viewer

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


@pytest.fixture(scope="module")
def browser():
    if not (CHROMIUM and CHROMEDRIVER):
        pytest.skip("chromium and chromedriver are not installed (scripts/setup-system.sh --browser installs them)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--disable-background-networking", "--window-size=1280,900"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def page(tiny_store, tmp_path_factory):
    url, facts = tiny_store
    out = write_viewer(url, tmp_path_factory.mktemp("viewer") / "viewer.html")
    with open_store(url, read_only=True) as store:
        expected = {r: _expected(scene_as_of(store, facts[r])) for r in ("r1", "r2", "r3")}
    return out, facts, expected


def _expected(scene) -> dict:
    return {"static": len(scene.statics), "dynamic": len(scene.tracks), "intersection": len(scene.intersections),
            "road": len(scene.roads), "poses": sum(len(a.seqs) for a in scene.agents), "loops": len(scene.loops),
            "links": len(scene.links), "other": len(scene.other)}


def _state(driver) -> dict:
    return json.loads(driver.execute_script(
        "const s = window.viewerState; return JSON.stringify({drawn: s.drawn, revision: s.revision, "
        "pose: s.poseRevision, events: s.events, hover: s.hover, errors: s.errors, ready: s.ready});"))


def _drawn(state: dict) -> dict:
    return {k: v for k, v in state["drawn"].items() if k not in ("events", "map")}


def test_the_page_needs_no_network(page):
    text = page[0].read_text(encoding="utf-8")
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", text, re.I)
    assert "http://" not in text and "https://" not in text
    assert "<script src" not in text and "<link" not in text


def test_viewer_draws_the_store_as_of_each_revision(browser, page):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    path, g, expected = page
    browser.get(path.as_uri())
    state = _state(browser)
    assert state["ready"] and state["errors"] == []
    assert browser.execute_script("return performance.getEntriesByType('resource').length;") == 0  # no requests
    assert state["revision"] == g["r3"] and state["pose"] == g["p2"]
    assert _drawn(state) == expected["r3"]

    # the slider, moved with real key presses: r3 -> r2 (the split undone) -> r1 (the merge undone)
    slider = browser.find_element(By.ID, "revision")
    slider.send_keys(Keys.ARROW_LEFT)
    state = _state(browser)
    assert state["revision"] == g["r2"] and _drawn(state) == expected["r2"]
    merge = [e for e in state["events"] if e["kind"] == "merge"]
    a, b, _ = g["lights"]
    assert len(merge) == 1 and sorted(n for n, _ in merge[0]["nodes"]) == sorted([a, b])
    events_text = browser.find_element(By.ID, "event-list").text
    assert f"merge: {a} ← absorbed {b}" in events_text and "delete" in events_text
    assert state["drawn"]["events"] >= 3  # the survivor, the absorbed light, the deleted car are highlighted
    slider.send_keys(Keys.ARROW_LEFT)
    state = _state(browser)
    assert state["revision"] == g["r1"] and state["pose"] == g["p1"] and _drawn(state) == expected["r1"]
    assert expected["r1"]["static"] == expected["r2"]["static"] + 1  # the merge: n -> n-1 between r1 and r2
    slider.send_keys(Keys.END)
    assert _state(browser)["revision"] == g["r3"]

    # a layer toggle hides the layer, and shows it again
    toggle = browser.find_element(By.ID, "layer-static")
    toggle.click()
    assert _state(browser)["drawn"]["static"] == 0
    toggle.click()
    assert _state(browser)["drawn"]["static"] == expected["r3"]["static"]
    assert _state(browser)["drawn"]["map"] == 0  # the map keyframes sit on the pose graphs: off by default
    browser.find_element(By.ID, "layer-map").click()
    assert _state(browser)["drawn"]["map"] == len(g["keyframes"]) > 0

    severe = [entry for entry in browser.get_log("browser") if entry["level"] == "SEVERE"]
    assert severe == []


def test_hover_shows_a_nodes_details(browser, page):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    path, g, _ = page
    browser.get(path.as_uri())
    light = g["lights"][2]  # alone in its corner of the map
    canvas = browser.find_element(By.ID, "map")
    x, y = browser.execute_script("return window.viewerState.screenOf(arguments[0]);", light)
    w, h = canvas.size["width"], canvas.size["height"]
    ActionChains(browser).move_to_element_with_offset(canvas, int(x - w / 2), int(y - h / 2)).perform()
    state = _state(browser)
    assert state["hover"] and state["hover"]["node_id"] == light
    tooltip = browser.find_element(By.ID, "tooltip")
    assert tooltip.is_displayed()
    assert f"node {light}" in tooltip.text and "traffic light" in tooltip.text and "version 1" in tooltip.text
    ActionChains(browser).move_by_offset(0, -int(y) + 2).perform()  # off every node: the tooltip goes
    assert not browser.find_element(By.ID, "tooltip").is_displayed()
    assert _state(browser)["errors"] == []


def test_viewer_on_a_simulated_city(browser, city_store, tmp_path):
    """The builder's real output (roads, tracks, merges at the join, the map layer when it writes one)."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    url, g = city_store
    path = write_viewer(url, tmp_path / "city.html")
    with open_store(url, read_only=True) as store:
        expected = {r: _expected(scene_as_of(store, g[r])) for r in ("r1", "r2")}
        revisions = [r.revision for r in store.graph_revisions()]
    assert revisions[-1] == g["r2"] and revisions[-2] == g["r1"]
    browser.get(path.as_uri())
    state = _state(browser)
    assert state["errors"] == [] and state["revision"] == g["r2"] and _drawn(state) == expected["r2"]
    assert sum(e["kind"] == "merge" for e in state["events"]) > 0
    browser.find_element(By.ID, "revision").send_keys(Keys.ARROW_LEFT)
    state = _state(browser)
    assert state["revision"] == g["r1"] and _drawn(state) == expected["r1"]
    assert [e for e in browser.get_log("browser") if e["level"] == "SEVERE"] == []
