"""The browser viewer: its server side (GET /, the AV2 route's ego_plan and include_scene, the shipped examples), and
the page itself in a real headless Chromium against a real ``vrd serve`` process."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from fastapi.testclient import TestClient

from ci import skip_or_fail_in_ci
from serve.app import create_app
from server_process import running_server

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "serve" / "static" / "examples"
PRESENT = 49  # AV2's present step
#: The viewer's definition of "moved" (serve/static/viewer.js: MOVED_TOP_N, MOVED_MIN_M), written again here.
MOVED_TOP_N, MOVED_MIN_M = 5, 0.1


@pytest.fixture(scope="module")
def client(export_artifacts):
    with TestClient(create_app(export_artifacts)) as c:
        yield c


@pytest.fixture(scope="module")
def real_scene(real_av2_dir):
    folder = next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir())
    return folder / f"scenario_{folder.name}.parquet", folder / f"log_map_archive_{folder.name}.json"


def av2_post(post, real_scene, **data):
    parquet, map_json = real_scene
    files = {"scenario": parquet.read_bytes(), "map": map_json.read_bytes()}
    return post("/v1/forecast/av2", files=files, data={k: str(v) for k, v in data.items()})


def moved_and_highlighted(base: dict, with_plan: dict, ego_id: str = "AV") -> tuple[dict, list]:
    """Max over time of the world-0 displacement per non-ego agent, and the top ones (the viewer's definition)."""
    without = {a["id"]: np.asarray(a["trajectory"]) for a in base["worlds"][0]["agents"]}
    planned = {a["id"]: np.asarray(a["trajectory"]) for a in with_plan["worlds"][0]["agents"]}
    moved = {i: float(np.linalg.norm(planned[i] - t, axis=1).max()) for i, t in without.items() if i != ego_id}
    ranked = sorted((i for i, m in moved.items() if m >= MOVED_MIN_M), key=lambda i: (-moved[i], i))
    return moved, ranked[:MOVED_TOP_N]


# --- the server side ---------------------------------------------------------------------------------------------
def test_page_and_its_files_are_served(client):
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "default-src 'self'" in page.headers["content-security-policy"]
    for asset in ("/static/viewer.js", "/static/viewer.css", "/static/examples/index.json"):
        assert client.get(asset).status_code == 200, asset
    assert client.get("/static/%2e%2e/app.py").status_code == 404  # no way out of serve/static
    assert "/" not in client.get("/openapi.json").json()["paths"]


def test_shipped_examples_are_small_valid_requests(client):
    entries = json.loads((EXAMPLES / "index.json").read_text())
    assert len(entries) >= 2
    for entry in entries:
        path = EXAMPLES / entry["file"]
        assert path.stat().st_size < 100_000, f"{path.name} is not small"
        body = json.loads(path.read_text())
        out = client.post("/v1/forecast", json=body)
        assert out.status_code == 200, out.text
        assert [a["id"] for a in out.json()["worlds"][0]["agents"]] == [a["id"] for a in body["agents"]]


def test_examples_come_from_the_generator():
    """An example body is the generated scenario at AV2's present: the ego's last row is its simulated state."""
    from datamodules.generate.av2_format import build_scenario
    from serve.examples import example_body

    body = example_body(0, 7)
    scenario, _ = build_scenario(0, 7)
    tracks = {t.track_id: t for t in scenario.tracks}
    ego = next(a for a in body["agents"] if a["is_ego"])
    state = next(s for s in tracks[ego["id"]].object_states if s.timestep == PRESENT)
    np.testing.assert_allclose(ego["history"][-1][:2], state.position, atol=0.006)
    for agent in body["agents"]:
        observed = {s.timestep for s in tracks[agent["id"]].object_states}
        assert PRESENT in observed and len(agent["history"]) <= PRESENT + 1
        assert agent["type"] == tracks[agent["id"]].object_type.value
    assert body["lanes"] and all(len(lane["centerline"]) >= 2 for lane in body["lanes"])


def assert_same_json(written, shipped, where: str) -> None:
    """``written`` equals ``shipped``: the same keys, lengths, strings and booleans; numbers within a rounding step
    (the files keep centimetres and centiradians)."""
    if isinstance(shipped, dict):
        assert isinstance(written, dict) and sorted(written) == sorted(shipped), where
        for key in shipped:
            assert_same_json(written[key], shipped[key], f"{where}.{key}")
    elif isinstance(shipped, list):
        assert isinstance(written, list) and len(written) == len(shipped), where
        for i, (a, b) in enumerate(zip(written, shipped)):
            assert_same_json(a, b, f"{where}[{i}]")
    elif isinstance(shipped, float) or (isinstance(shipped, int) and not isinstance(shipped, bool)):
        assert isinstance(written, (int, float)) and not isinstance(written, bool), where
        assert abs(written - shipped) <= 0.011, (where, written, shipped)
    else:
        assert written == shipped, where


def test_the_shipped_examples_are_what_python_m_serve_examples_writes(tmp_path, capsys):
    """README: the examples under ``serve/static/examples/`` are "rewritten by ``python -m serve.examples``". They
    had been written by the simulator before SUMO (the same scenario ids, other agents and lanes), and the command's
    default scenes (0, 1, 2) were not the shipped ones (1, 2, 7): running it changed the viewer's menu."""
    from serve.examples import main

    main(["--out", str(tmp_path)])
    written = sorted(path.name for path in tmp_path.iterdir())
    assert written == sorted(path.name for path in EXAMPLES.iterdir())
    for name in written:
        # Equal values, not bytes: SUMO on another CPU may put a coordinate on the other side of a centimetre's
        # rounding, which changes no scene. Ids, types, lengths and keys must be the same exactly.
        assert_same_json(json.loads((tmp_path / name).read_text()), json.loads((EXAMPLES / name).read_text()), name)
    assert len(capsys.readouterr().out.splitlines()) == len(written) - 1  # a title per scene (not index.json)


def test_av2_route_returns_the_scene_it_read(client, real_scene):
    out = av2_post(client.post, real_scene, include_scene="true").json()
    frame = pd.read_parquet(real_scene[0])
    answer_ids = [a["id"] for a in out["worlds"][0]["agents"]]
    scene = out["scene"]
    assert [a["id"] for a in scene["agents"]] == answer_ids
    for agent in scene["agents"]:
        rows = frame[(frame.track_id == agent["id"]) & (frame.timestep <= PRESENT) & (frame.timestep > PRESENT - 40)]
        assert agent["type"] == rows.object_type.iloc[0]
        assert agent["is_ego"] == (agent["id"] == "AV")
        np.testing.assert_allclose(agent["history"], rows.sort_values("timestep")[["position_x", "position_y"]], atol=1e-3)
    kinds = {line["type"] for line in scene["map"]}
    assert {"lane_centerline", "lane_boundary", "crosswalk"} <= kinds
    # The map is the one uploaded: every crosswalk corner the service drew is a corner of the JSON's crossings.
    crossings = json.loads(real_scene[1].read_text())["pedestrian_crossings"].values()
    corners = np.array([[p["x"], p["y"]] for c in crossings for p in c["edge1"] + c["edge2"]])
    for line in scene["map"]:
        if line["type"] == "crosswalk":
            gaps = np.linalg.norm(np.asarray(line["points"])[:, None] - corners[None], axis=-1).min(axis=1)
            assert gaps.max() < 0.01
    assert "scene" not in av2_post(client.post, real_scene).json()


def test_av2_route_follows_an_ego_plan(client, real_scene):
    base = av2_post(client.post, real_scene, include_scene="true").json()
    ego = next(a for a in base["scene"]["agents"] if a["is_ego"])
    present = np.asarray(ego["history"][-1])
    heading = present - np.asarray(ego["history"][-2])
    heading /= np.linalg.norm(heading)
    left = np.array([-heading[1], heading[0]])
    t = np.arange(1, 61)[:, None] * 0.1
    plan = (present + heading * 6.0 * t + left * 0.4 * t**2).tolist()  # a left turn at 6 m/s
    out = av2_post(client.post, real_scene, ego_plan=json.dumps(plan), num_worlds=2)
    assert out.status_code == 200, out.text
    av = next(a for a in out.json()["worlds"][0]["agents"] if a["id"] == "AV")
    np.testing.assert_allclose(av["trajectory"], plan, atol=1e-3)
    moved, _ = moved_and_highlighted(base, out.json())
    assert max(moved.values()) > 0.05, "the plan did not reach any other agent's forecast"
    for bad, where in ((json.dumps([[0.0, 0.0]] * 61), "at most 60"), ("[[1, NaN]]", "finite"),
                       ("[[1, 2, 3]]", "[0]"), ("[]", "at least 1"), ("{", "JSON")):
        response = av2_post(client.post, real_scene, ego_plan=bad)
        assert response.status_code == 422, (bad, response.text)
        detail = response.json()["detail"][0]
        assert detail["loc"] == ["body", "ego_plan"] and where in detail["msg"], (bad, detail)


# --- the page in a real browser ----------------------------------------------------------------------------------
def _poster(url: str):
    import httpx

    return lambda path, **kwargs: httpx.post(url + path, timeout=60, **kwargs)


def _chromium():
    """Debian's chromium and chromium-driver; in CI (CI=true) their absence fails instead of skipping."""
    found = {name: shutil.which(name) for name in ("chromium", "chromedriver")}
    try:
        import selenium  # noqa: F401
    except ImportError:
        found["selenium (pip)"] = None
    missing = [name for name, path in found.items() if not path]
    if missing:
        message = f"the browser test needs {missing} (apt-get install chromium chromium-driver; pip install selenium)"
        skip_or_fail_in_ci(message)
    return found["chromium"], found["chromedriver"]


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    binary, driver = _chromium()
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    profile = tmp_path_factory.mktemp("chromium-profile")
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--window-size=1400,900"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    chrome = webdriver.Chrome(service=Service(driver), options=options)
    chrome.set_page_load_timeout(30)
    yield chrome
    chrome.quit()


def _wait_state(browser, timeout=30.0) -> str:
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(browser, timeout).until(
        lambda b: b.execute_script("return document.body.dataset.state") in ("ready", "error")
    )
    return browser.execute_script("return document.body.dataset.state")


def _listed_agents(browser) -> list[str]:
    return browser.execute_script("return [...document.querySelectorAll('#agents tbody tr')].map(r => r.dataset.id)")


def _ink(browser) -> float:
    """The share of canvas pixels that differ from the background: something was drawn."""
    return browser.execute_script(
        "const c = document.getElementById('canvas'), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
        "let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 0) n++; return n / (d.length / 4);"
    )


def test_viewer_in_a_real_browser(browser, export_artifacts, real_scene, tmp_path):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    with running_server(export_artifacts, tmp_path / "server.log") as url:
        browser.get(url + "/")
        by_id = lambda name: browser.find_element(By.ID, name)  # noqa: E731

        # 1. The real AV2 scene, uploaded through the page; the answer it shows is the service's.
        by_id("scenario-file").send_keys(str(real_scene[0]))
        by_id("map-file").send_keys(str(real_scene[1]))
        by_id("av2-submit").click()
        assert _wait_state(browser) == "ready", by_id("error").text
        base = av2_post(_poster(url), real_scene, num_worlds=3).json()
        assert sorted(_listed_agents(browser)) == sorted(a["id"] for a in base["worlds"][0]["agents"])
        assert _listed_agents(browser)[0] == "AV"
        legend = browser.execute_script("return [...document.querySelectorAll('#legend li')].map(l => +l.dataset.probability)")
        np.testing.assert_allclose(legend, [w["probability"] for w in base["worlds"]], atol=1e-6)
        assert _ink(browser) > 0.02
        # Framed: every forecast agent's present position is inside the canvas.
        inside = browser.execute_script(
            "const v = window.vrdViewer, c = document.getElementById('canvas').getBoundingClientRect();"
            "return v.state.scene.agents.every(a => { const [x, y] = v.toScreen(a.history[a.history.length - 1]);"
            "  return x >= 0 && y >= 0 && x <= c.width && y <= c.height; });"
        )
        assert inside

        # 2. Hover over the ego: its id, type and the distance between worlds.
        canvas = by_id("canvas")
        ego_xy = browser.execute_script(
            "const s = window.vrdViewer.state, e = s.scene.agents.find(a => a.is_ego);"
            "return window.vrdViewer.toScreen(e.history[e.history.length - 1]);"
        )
        size = canvas.size
        ActionChains(browser).move_to_element_with_offset(
            canvas, int(ego_xy[0] - size["width"] / 2), int(ego_xy[1] - size["height"] / 2)
        ).perform()
        tooltip = by_id("tooltip").text
        assert "AV" in tooltip and "vehicle" in tooltip and "world 2 vs 1" in tooltip, tooltip

        # 3. Sketch a path for the ego: from the ego, a turn to the left of its heading, drawn with the mouse.
        browser.find_element(By.CSS_SELECTOR, "input[name=mode][value=sketch]").click()
        heading = browser.execute_script(
            "const e = window.vrdViewer.state.scene.agents.find(a => a.is_ego), h = e.history, n = h.length;"
            "const a = window.vrdViewer.toScreen(h[n - 6]), b = window.vrdViewer.toScreen(h[n - 1]);"
            "const d = Math.hypot(b[0] - a[0], b[1] - a[1]) || 1; return [(b[0] - a[0]) / d, (b[1] - a[1]) / d];"
        )
        by_id("plan-speed").clear()
        by_id("plan-speed").send_keys("7")
        left = [heading[1], -heading[0]]  # screen y points down
        chain = ActionChains(browser).move_to_element_with_offset(
            canvas, int(ego_xy[0] - size["width"] / 2), int(ego_xy[1] - size["height"] / 2)
        ).click_and_hold()
        last = np.zeros(2)
        for s in np.linspace(0.1, 1.0, 10):
            point = np.array(heading) * 120 * s + np.array(left) * 80 * s**2
            step = np.round(point - last).astype(int)
            chain.move_by_offset(int(step[0]), int(step[1]))
            last = last + step
        chain.release().perform()
        assert _wait_state(browser) == "ready", by_id("error").text
        WebDriverWait(browser, 30).until(lambda b: b.execute_script("return window.vrdViewer.state.cf !== null"))
        plan = browser.execute_script("return window.vrdViewer.state.plan")
        assert len(plan) == 60
        steps = np.linalg.norm(np.diff(np.asarray(plan), axis=0), axis=1)
        assert np.all(steps <= 0.7 + 1e-6) and steps[:10].min() > 0.69, "7 m/s at 10 Hz along the sketch"

        # The same plan sent directly: the page's highlighted set and distances are the two JSON answers'.
        direct = av2_post(_poster(url), real_scene,
                          num_worlds=3, ego_plan=json.dumps(plan)).json()
        moved, highlighted = moved_and_highlighted(base, direct)
        assert highlighted, "no agent moved: the check below would be empty"
        shown = browser.execute_script(
            "return [...document.querySelectorAll('#moved-list li')].map(l => [l.dataset.id, +l.dataset.moved])"
        )
        assert [i for i, _ in shown] == highlighted
        np.testing.assert_allclose([m for _, m in shown], [moved[i] for i in highlighted], rtol=1e-9, atol=1e-9)
        rows = browser.execute_script(
            "return [...document.querySelectorAll('#agents tbody tr.moved')].map(r => r.dataset.id)"
        )
        assert sorted(rows) == sorted(highlighted)
        browser.execute_script("document.getElementById('time').value = 30; document.getElementById('time').oninput({target: document.getElementById('time')})")
        screenshot = tmp_path / "viewer.png"
        assert browser.save_screenshot(str(screenshot)) and screenshot.stat().st_size > 20_000
        if os.environ.get("VRD_VIEWER_SCREENSHOTS"):  # to look at them: a folder to copy them to
            shutil.copy(screenshot, Path(os.environ["VRD_VIEWER_SCREENSHOTS"]) / "viewer_av2.png")

        # 4. Drag the end of the ego's dreamed path: the plan bends towards the new end, in proportion to time.
        by_id("clear-plan").click()
        browser.find_element(By.CSS_SELECTOR, "input[name=mode][value=drag]").click()
        planned = np.asarray(next(a for a in base["worlds"][0]["agents"] if a["id"] == "AV")["trajectory"])
        end = browser.execute_script("return window.vrdViewer.toScreen(arguments[0])", planned[-1].tolist())
        ActionChains(browser).move_to_element_with_offset(
            canvas, int(round(end[0] - size["width"] / 2)), int(round(end[1] - size["height"] / 2))
        ).click_and_hold().move_by_offset(20, 0).move_by_offset(20, 0).release().perform()
        WebDriverWait(browser, 30).until(lambda b: b.execute_script("return window.vrdViewer.state.cf !== null"))
        assert _wait_state(browser) == "ready", by_id("error").text
        dragged = np.asarray(browser.execute_script("return window.vrdViewer.state.plan"))
        scale = browser.execute_script("return window.vrdViewer.state.view.scale")
        shift = dragged - planned
        np.testing.assert_allclose(shift[-1], [40 / scale, 0.0], atol=1e-6)
        np.testing.assert_allclose(shift, shift[-1] * (np.arange(1, 61) / 60)[:, None], atol=1e-9)
        direct = av2_post(_poster(url), real_scene, num_worlds=3, ego_plan=json.dumps(dragged.tolist())).json()
        moved, highlighted = moved_and_highlighted(base, direct)
        shown = browser.execute_script("return [...document.querySelectorAll('#moved-list li')].map(l => l.dataset.id)")
        assert shown == highlighted

        # 5. Play animates at 10 Hz.
        by_id("play").click()
        t0, started = browser.execute_script("return window.vrdViewer.state.t"), time.monotonic()
        time.sleep(1.0)
        t1 = browser.execute_script("return window.vrdViewer.state.t")
        elapsed = time.monotonic() - started
        by_id("play").click()
        # One step a tick, never faster than 10 Hz (a busy machine may make it slower).
        assert 1 <= t1 - t0 <= 10 * elapsed + 1, (t0, t1, elapsed)

        # 6. A server error is shown as the server's message.
        bad = tmp_path / "scenario_bad.parquet"
        bad.write_bytes(b"not a parquet")
        by_id("scenario-file").send_keys(str(bad))
        by_id("av2-submit").click()
        assert _wait_state(browser) == "error"
        error = by_id("error").text
        assert "HTTP 422" in error and "body.scenario" in error, error

        # 7. An example scene shipped with the service.
        by_id("example-submit").click()
        assert _wait_state(browser) == "ready", by_id("error").text
        example = json.loads((EXAMPLES / json.loads((EXAMPLES / "index.json").read_text())[0]["file"]).read_text())
        assert sorted(_listed_agents(browser)) == sorted(a["id"] for a in example["agents"])
        assert _ink(browser) > 0.02
        shot = tmp_path / "viewer_example.png"
        browser.save_screenshot(str(shot))
        if os.environ.get("VRD_VIEWER_SCREENSHOTS"):
            shutil.copy(shot, Path(os.environ["VRD_VIEWER_SCREENSHOTS"]) / "viewer_example.png")

        # Nothing was fetched from another host, and the page logged no error but the 422 it was sent.
        resources = browser.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
        assert resources and all(name.startswith(url + "/") for name in resources), resources
        errors = [e["message"] for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert all("status of 422" in message for message in errors), errors


def _worlds_menu(browser) -> list[str]:
    return browser.execute_script("return [...document.getElementById('num-worlds').options].map(o => o.value)")


def test_viewer_offers_the_served_models_worlds(browser, eight_world_artifacts, tmp_path):
    """The worlds menu is 1 to /v1/model's ``limits.max_num_worlds`` (it offered 1 to 6 whatever the model dreams),
    3 chosen at first, and a forecast of its most has that many worlds."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.select import Select
    from selenium.webdriver.support.ui import WebDriverWait

    env = {"VRD_WARMUP": "0", "VRD_FEATURIZE_PROCESSES": "0"}
    with running_server(eight_world_artifacts, tmp_path / "server.log", env=env) as url:
        import httpx

        most = httpx.get(url + "/v1/model", timeout=30).json()["limits"]["max_num_worlds"]
        assert most == 8
        browser.get(url + "/")
        WebDriverWait(browser, 30).until(lambda b: len(_worlds_menu(b)) > 1)
        assert _worlds_menu(browser) == [str(k) for k in range(1, most + 1)]
        menu = Select(browser.find_element(By.ID, "num-worlds"))
        assert menu.first_selected_option.text == "3"
        menu.select_by_visible_text(str(most))
        browser.find_element(By.ID, "example-submit").click()
        assert _wait_state(browser) == "ready", browser.find_element(By.ID, "error").text
        assert browser.execute_script("return window.vrdViewer.state.base.worlds.length") == most


def test_viewer_asks_for_the_api_key_once(browser, export_artifacts, tmp_path):
    """With a key on the server: the page loads without it, asks on the first 401, and then sends it as a bearer."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    key = "viewer-test-key-7f3a"
    with running_server(export_artifacts, tmp_path / "server.log", env={"VRD_API_KEY": key}) as url:
        example = json.loads((EXAMPLES / json.loads((EXAMPLES / "index.json").read_text())[0]["file"]).read_text())
        assert _poster(url)("/v1/forecast", json=example).status_code == 401  # the server does want the key
        browser.get(url + "/")
        by_id = lambda name: browser.find_element(By.ID, name)  # noqa: E731
        dialog_shown = lambda b: by_id("key-dialog").is_displayed()  # noqa: E731

        by_id("example-submit").click()  # -> 401 -> the page asks
        WebDriverWait(browser, 30).until(dialog_shown)
        by_id("key-input").send_keys("a-wrong-key")
        by_id("key-input").submit()
        assert _wait_state(browser) == "error"
        assert "HTTP 401" in by_id("error").text and "API key" in by_id("error").text, by_id("error").text

        by_id("example-submit").click()  # a wrong key is forgotten: asked again
        WebDriverWait(browser, 30).until(dialog_shown)
        by_id("key-input").send_keys(key)
        by_id("key-input").submit()
        assert _wait_state(browser) == "ready", by_id("error").text
        assert sorted(_listed_agents(browser)) == sorted(a["id"] for a in example["agents"])
        # The model's worlds, asked for once the key is known (before it, /v1/model answered 401).
        WebDriverWait(browser, 30).until(lambda b: _worlds_menu(b) == [str(k) for k in range(1, 7)])

        browser.execute_script("document.body.dataset.state = 'reloading'")
        by_id("example-submit").click()  # the key is kept: no second question
        assert _wait_state(browser) == "ready" and not dialog_shown(browser)
