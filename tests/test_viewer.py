"""The viewer page at `/` (server/viewer.py, server/static): its files and streams over real HTTP, the
committed SDK bundle against a fresh build, and the page itself in a real headless Chromium (Debian's
chromium and chromium-driver, driven by selenium) running both feeds on a real IJRR slice."""

from __future__ import annotations

import io
import shutil
import subprocess
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson
import pytest
from server_support import ServerThread

from pepnet import BUNDLED_MODEL
from pepnet.events import cut_windows
from pepnet.filter import smooth
from pepnet.model.data.eventtext import parse_events
from pepnet.server.viewer import STATIC

ROOT = Path(__file__).resolve().parent.parent
TS = ROOT / "clients" / "typescript"
EVENTS = ROOT / "tests" / "fixtures" / "ijrr" / "shapes_rotation" / "events.txt"
TOKEN = "viewer-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
# The server's feed is the server's poses exactly. The page's own feed runs onnxruntime-web's WASM
# kernels, whose sums round differently from native onnxruntime's: up to 1.3e-5 in translation and
# 1.5e-5 in the Euler angles on this slice with the bundled model (docs/EXPORT.md: up to 3.1e-5
# over all outputs on 8 windows), so it is held to 5e-5.
TOLERANCE = {"upload": 1e-5, "local": 5e-5}
CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")


@pytest.fixture(scope="module")
def server():
    s = ServerThread(model=BUNDLED_MODEL, auth_token=TOKEN, max_batch=4)
    yield s
    s.stop()


def sse(text: str) -> list[tuple[str, Any]]:
    """A server-sent event stream's (event, JSON data) pairs."""
    out = []
    for block in text.strip().split("\n\n"):
        fields = dict(line.split(": ", 1) for line in block.split("\n"))
        out.append((fields["event"], orjson.loads(fields["data"])))
    return out


def rest_poses(url: str) -> list[dict[str, Any]]:
    """The server's /v1/poses answer for the fixture's windows, cut by the shared rule."""
    ev = parse_events(EVENTS.read_bytes(), EVENTS, 240, 180)
    windows = [
        {"t": ev.t[a:b].tolist(), "x": ev.x[a:b].tolist(), "y": ev.y[a:b].tolist(), "seq": i}
        for i, (a, b) in enumerate(cut_windows(len(ev), 1024))
    ]
    r = httpx.post(f"{url}/v1/poses", json={"windows": windows}, headers=AUTH, timeout=60)
    assert r.status_code == 200, r.text
    return r.json()["poses"]


def numbers(pose: dict[str, Any]) -> np.ndarray:
    return np.array([*pose["translation"], *pose["quaternion"], *pose["euler"]])


def test_page_files_are_open_and_streams_need_the_token(server):
    with httpx.Client(base_url=server.url, timeout=60) as http:
        page = http.get("/")
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        assert '<canvas id="view"' in page.text
        assert http.get("/viewer/viewer.mjs").headers["content-type"].startswith("text/javascript")
        wasm = http.get("/viewer/vendor/onnxruntime-web/ort-wasm-simd-threaded.wasm")
        assert wasm.headers["content-type"] == "application/wasm" and wasm.content[:4] == b"\0asm"
        assert http.get("/viewer/%2E%2E/viewer.py").status_code == 404
        assert http.get("/viewer/nothing.js").status_code == 404
        for method, path in [("POST", "stream"), ("GET", "simulate"), ("GET", "model.onnx")]:
            assert http.request(method, f"/v1/viewer/{path}").status_code == 401, path
        model = http.get("/v1/viewer/model.onnx", headers=AUTH)
        assert model.content == Path(BUNDLED_MODEL).read_bytes()


def test_stream_of_an_uploaded_events_txt_is_the_servers_poses(server):
    r = httpx.post(f"{server.url}/v1/viewer/stream", content=EVENTS.read_bytes(), headers=AUTH, timeout=60)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
    events = sse(r.text)
    assert [e for e, _ in events] == ["info"] + ["pose"] * 5 + ["end"]
    assert events[0][1] == {"windows": 5, "events": 6000, "model": "pepnet"}
    expected = rest_poses(server.url)
    for (_, got), want in zip(events[1:-1], expected, strict=True):
        assert (got["seq"], got["timestamp_us"]) == (want["seq"], want["timestamp_us"])
        np.testing.assert_allclose(numbers(got), numbers(want), atol=1e-6)


def test_stream_refusals_name_the_field(server):
    bad = EVENTS.read_bytes().replace(b"\n", b"\n0.5 300 10 1\n", 1)
    r = httpx.post(f"{server.url}/v1/viewer/stream", content=bad, headers=AUTH)
    assert r.status_code == 400 and "events.txt:2" in r.json()["error"], r.text
    short = b"".join(EVENTS.read_bytes().splitlines(keepends=True)[:1000])
    r = httpx.post(f"{server.url}/v1/viewer/stream", content=short, headers=AUTH)
    assert r.status_code == 400
    assert r.json()["error"] == "events.txt: a window needs 1025 events, got 1000 in the file"
    for windows in ["0", "2001", "many"]:
        r = httpx.get(f"{server.url}/v1/viewer/simulate", params={"windows": windows}, headers=AUTH)
        assert r.status_code == 400 and r.json()["field"] == "windows", r.text
    r = httpx.get(f"{server.url}/v1/viewer/simulate", params={"path": "-1"}, headers=AUTH)
    assert r.status_code == 400 and r.json()["error"] == "path: must be an integer in 0..2147483647, got '-1'"


def scene_model(folder: Path) -> Path:
    """A PEPNet-tiny (fresh weights) whose metadata names a simulated scene and one training path."""
    from pepnet.export import export_onnx
    from pepnet.model.checkpoint import Checkpoint, LabelStats
    from pepnet.model.config import get_config
    from pepnet.model.pepnet import build

    scene = {"texture": "shapes", "scene_seed": 3, "paths": [{"motion_seed": 2001}]}
    ckpt = Checkpoint(
        config=get_config("pepnet-tiny"),
        state_dict=build("pepnet-tiny").state_dict(),
        label_stats=LabelStats([0.0] * 6, [1.0] * 6),
        data_summary={"scene": scene},
    )
    return export_onnx(ckpt, folder / "scene.onnx")


def test_simulated_stream_is_a_path_the_model_never_saw_with_its_ground_truth(tmp_path):
    pytest.importorskip("scipy", reason="the simulator needs scipy (the train extra)")
    s = ServerThread(model=scene_model(tmp_path))
    try:
        r = httpx.get(f"{s.url}/v1/viewer/simulate", params={"windows": "3"}, timeout=300)
        assert r.status_code == 200, r.text
        events = sse(r.text)
        assert [e for e, _ in events] == ["info", "truth", "pose", "pose", "pose", "end"]
        truth = events[1][1]
        assert len(truth["t_us"]) == len(truth["translation"]) == len(truth["quaternion"]) > 1
        times = [p["timestamp_us"] for _, p in events[2:5]]
        assert truth["t_us"][0] <= times[0] < times[-1] <= truth["t_us"][-1]
        # The default path is a held-out one the metadata does not list (2001 is), so not the same path.
        other = sse(httpx.get(f"{s.url}/v1/viewer/simulate", params={"windows": "3", "path": "2001"}).text)
        assert other[1][1]["translation"][:50] != truth["translation"][:50]
    finally:
        s.stop()


def test_simulated_stream_needs_a_model_of_a_simulated_scene():
    s = ServerThread()  # the test model: trained on one recorded sequence, no simulated scene
    try:
        r = httpx.get(f"{s.url}/v1/viewer/simulate", params={"windows": "3"}, timeout=60)
        assert r.status_code == 400 and r.json()["field"] == "model", r.text
        assert "names no simulated scene" in r.json()["error"]
    finally:
        s.stop()


@pytest.mark.skipif(
    not (TS / "node_modules" / "esbuild").is_dir() or shutil.which("node") is None,
    reason="node or clients/typescript/node_modules is missing (run `make clients-setup`)",
)
def test_committed_bundle_is_what_the_build_writes(tmp_path):
    subprocess.run(["node", "scripts/viewer.cjs", str(tmp_path)], cwd=TS, check=True, timeout=300)
    built = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    vendor = STATIC / "vendor"
    committed = sorted(p.relative_to(vendor) for p in vendor.rglob("*") if p.is_file())
    assert built == committed
    for name in built:
        assert (tmp_path / name).read_bytes() == (vendor / name).read_bytes(), (
            f"server/static/vendor/{name} is stale: run `npm run viewer` in clients/typescript"
        )


def chromium() -> Any:
    missing = [name for name, path in [("chromium", CHROMIUM), ("chromium-driver", CHROMEDRIVER)] if not path]
    if missing:
        pytest.skip(f"Debian's {' and '.join(missing)} missing: apt-get install {' '.join(missing)}")
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium missing: pip install selenium")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1400,900"]:
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(options=options, service=webdriver.ChromeService(executable_path=CHROMEDRIVER))


def run_feed(driver: Any, button: str) -> list[dict[str, Any]]:
    from selenium.webdriver.support.ui import WebDriverWait

    driver.find_element("id", button).click()
    state = "return window.pepnetViewer.state"
    WebDriverWait(driver, 180).until(lambda d: d.execute_script(state) in ("done", "error"))
    assert driver.execute_script(state) == "done", driver.execute_script("return window.pepnetViewer.error")
    return driver.execute_script("return window.pepnetViewer.poses")


def test_viewer_in_chromium_draws_both_feeds_with_the_servers_poses(server, tmp_path):
    from PIL import Image
    from selenium.webdriver.support.ui import WebDriverWait

    expected = rest_poses(server.url)
    driver = chromium()
    try:
        driver.get(f"{server.url}/#token={TOKEN}")
        WebDriverWait(driver, 60).until(lambda d: "N = 1024" in d.find_element("id", "model").text)
        driver.find_element("id", "events").send_keys(str(EVENTS))
        for button in ["upload", "local"]:
            shown = run_feed(driver, button)
            assert [(p["seq"], p["timestampUs"]) for p in shown] == [
                (p["seq"], p["timestamp_us"]) for p in expected
            ], button
            diff = np.abs(np.array([numbers(p) for p in shown]) - np.array([numbers(p) for p in expected]))
            assert diff.max() <= TOLERANCE[button], (button, diff.max(axis=0))
            text = driver.find_element("id", "translation").text
            shown_last = [float(v) for v in text.split()]
            np.testing.assert_allclose(shown_last, expected[-1]["translation"], atol=TOLERANCE[button])
            assert float(driver.find_element("id", "latency").text) > 0

        # The pose filter toggle: the SDK's PoseFilter over the page's poses, as the reference's.
        driver.find_element("id", "filter").click()
        raw = driver.execute_script("return window.pepnetViewer.poses")
        filtered = driver.execute_script("return window.pepnetViewer.filtered")
        x, q = smooth(
            [p["timestampUs"] for p in raw], [p["translation"] for p in raw], [p["quaternion"] for p in raw]
        )
        np.testing.assert_allclose([p["translation"] for p in filtered], x, atol=1e-12)
        np.testing.assert_allclose([p["quaternion"] for p in filtered], q, atol=1e-12)
        shown_last = [float(v) for v in driver.find_element("id", "translation").text.split()]
        np.testing.assert_allclose(shown_last, x[-1], atol=1e-6)
        assert not np.allclose(x[1:], [p["translation"] for p in raw][1:], atol=1e-6)

        # The trajectory as drawn: every point of the path and the middle of every segment is ink
        # (within a pixel), where the canvas's corner is background.
        png = Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB")
        points = np.array(driver.execute_script("return window.pepnetViewer.screenPoints()"))
        box = driver.execute_script("return document.getElementById('view').getBoundingClientRect().toJSON()")
        scale = png.width / driver.execute_script("return window.innerWidth")
        background = png.getpixel((int((box["left"] + 3) * scale), int((box["top"] + 3) * scale)))
        assert background == (255, 255, 255)
        along = np.concatenate([points, (points[1:] + points[:-1]) / 2])
        for x, y in along * scale:
            near = [png.getpixel((int(x) + dx, int(y) + dy)) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
            assert any(sum(abs(a - b) for a, b in zip(c, background, strict=True)) > 60 for c in near), (x, y)
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == []
    finally:
        driver.quit()
