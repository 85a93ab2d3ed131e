"""``hil view``: a run in 3D in the browser, tested in Debian's headless Chromium (issue 16).

HIL_VIEW_RUN=RUN_DIR runs the browser test on that run directory instead of a short run of
its own (the README's screenshot is the default run's: HIL_VIEW_SCREENSHOT=PATH saves it).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.common.journal import read_journal
from hil.planning.plan_store import load_plan_file

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "default.toml"
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
#: headless, software WebGL, and nothing that reaches out to the network (this machine's is closed)
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A short selected run with the default config's injected reflex (a lost way-point and a
    homing exposure), or the run directory HIL_VIEW_RUN names."""
    if os.environ.get("HIL_VIEW_RUN"):
        return Path(os.environ["HIL_VIEW_RUN"])
    tmp = tmp_path_factory.mktemp("view")
    out = tmp / "runs"
    overrides = ["trajectory.kind='selected'", "trajectory.n_side=3", "trajectory.select_count=10",
                 "planning.workers=1", "calibration.enabled=false", "detector.flats=0",
                 f"planning.cache_dir='{tmp / 'cache'}'", f"run.output_dir='{out}'", "run.exposure_s=0.1"]
    args = [sys.executable, "-m", "hil.cli", "run", "--config", str(CONFIG)]
    for o in overrides:
        args += ["--set", o]
    res = subprocess.run(args, capture_output=True, text=True, cwd=tmp, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    (d,) = [p for p in out.iterdir() if p.is_dir()]
    return d


def _expected_markers(d: Path) -> dict[str, int]:
    """Marker counts per status, from the plan and the journal read here (not by the viewer)."""
    plan = load_plan_file(d / "plan.json", None, None)
    records = read_journal(d / "journal.jsonl")
    reached = {r["waypoint"] for r in records if r["type"] == "exposure" and r.get("use") and not r.get("homing")}
    lost = {r["waypoint"] for r in records if r["type"] == "failed"} - reached
    homing = sum(1 for r in records if r["type"] == "exposure" and r.get("homing"))
    st = [str(s) for s in plan.status]
    out = {"reached": len(reached), "lost": len(lost), "pending": st.count("planned") - len(reached) - len(lost),
           "not_selected": st.count("not_selected"), "homing": homing,
           "unreachable": len(st) - st.count("planned") - st.count("not_selected")}
    return {k: v for k, v in out.items() if v}


def _image(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=float)


def _wait(cond, timeout_s: float, what: str) -> None:
    t = time.monotonic()
    while not cond():
        if time.monotonic() - t > timeout_s:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.2)


def test_the_view_of_a_run_in_headless_chromium(run_dir, tmp_path):
    from playwright.sync_api import sync_playwright

    from hil.reporting.viewer import RunViewer

    assert Path(CHROMIUM).exists(), f"{CHROMIUM} missing: scripts/bootstrap.sh --test installs Debian's chromium"
    viewer = RunViewer(run_dir, port=0, log=lambda s: None)
    url = viewer.start()
    try:
        assert url.startswith("http://127.0.0.1:")
        nodes = viewer.nodes()
        for name in [f"link{i}" for i in range(8)] + ["beam", "source", "detector", "cylinder", "sample"]:
            assert nodes.get(name) == 1, (name, nodes)
        markers = {k.split("/", 1)[1]: v for k, v in nodes.items() if k.startswith("markers/")}
        assert markers == _expected_markers(run_dir)
        assert sum(v for k, v in markers.items() if k != "homing") == len(load_plan_file(run_dir / "plan.json").status)
        assert "projection" in nodes  # the last image on the detector
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(url)
                page.wait_for_selector("canvas", timeout=60_000)
                _wait(lambda: len(viewer.server.get_clients()) > 0, 60, "the page's websocket")
                # the scene is drawn when the screenshot's middle (the arm, the beam) is no longer plain
                _wait(lambda: _image(page.screenshot())[200:600, 300:900].std() > 10, 60, "the scene to render")
                time.sleep(2.0)
                end = _image(page.screenshot(path=str(tmp_path / "end.png")))
                assert end.std() > 10  # not blank
                viewer.handles["slider"].value = 0  # back to the start: the arm at home, no reached marker
                _wait(lambda: viewer.current == 0, 10, "frame 0")
                time.sleep(3.0)
                start = _image(page.screenshot(path=str(tmp_path / "start.png")))
                assert start.std() > 10
                assert np.abs(start - end).mean() > 0.5, "moving the time slider changed nothing on the page"
                assert page.locator("text=frame 0 /").count() >= 1  # the text follows the slider
                viewer.handles["slider"].value = len(viewer.frames) - 1
                time.sleep(3.0)
                if os.environ.get("HIL_VIEW_SCREENSHOT"):
                    page.screenshot(path=os.environ["HIL_VIEW_SCREENSHOT"])
            finally:
                browser.close()
    finally:
        viewer.stop()


def test_the_timeline_follows_the_journal(run_dir, tmp_path):
    """Frame by frame: the statuses after the last frame are the journal's; a journal that grows
    (a running run, --follow) adds frames."""
    from hil.reporting.viewer import FRAME_RECORDS, RunViewer, load_run_data, timeline

    frames = timeline(load_run_data(run_dir))
    records = read_journal(run_dir / "journal.jsonl")
    assert len(frames) == 1 + sum(r["type"] in FRAME_RECORDS for r in records)
    last = {s: int(np.sum(frames[-1].status == s)) for s in ("reached", "lost", "pending", "not_selected")}
    want = _expected_markers(run_dir)
    assert {k: v for k, v in last.items() if v} == {k: v for k, v in want.items() if k in last}
    assert len(frames[-1].homing) == want.get("homing", 0)
    # a copy of the run whose journal is cut in half, then written on
    live = tmp_path / "live"
    shutil.copytree(run_dir, live, ignore=shutil.ignore_patterns("*.tif*"))
    lines = (run_dir / "journal.jsonl").read_text().splitlines(keepends=True)
    (live / "journal.jsonl").write_text("".join(lines[: len(lines) // 2]))
    viewer = RunViewer(live, port=0, follow=True, follow_hz=10.0, log=lambda s: None)
    viewer.start()
    try:
        first = len(viewer.frames)
        assert viewer.current == first - 1
        with open(live / "journal.jsonl", "a") as fh:
            fh.write("".join(lines[len(lines) // 2:]))
        _wait(lambda: len(viewer.frames) == len(frames), 10, "the viewer to read the grown journal")
        assert first < len(frames)
        # nobody is looking: the frames are added, not drawn; a browser that connects gets the latest
        assert viewer.current == first - 1 and viewer._catch_up
        viewer._on_connect(None)
        assert viewer.current == len(frames) - 1
    finally:
        viewer.stop()


def _hil(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def test_a_missing_or_damaged_run_directory_is_a_clear_error(run_dir, tmp_path):
    res = _hil("view", str(tmp_path / "nope"))
    assert res.returncode == 2 and "nope: no such run directory" in res.stderr, res.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    res = _hil("view", str(empty))
    assert res.returncode == 2 and "not a run directory (no scenario.toml)" in res.stderr, res.stderr
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken, ignore=shutil.ignore_patterns("*.tif*"))
    text = (broken / "plan.json").read_text()
    (broken / "plan.json").write_text(text[: len(text) // 2])
    res = _hil("view", str(broken))
    assert res.returncode == 2 and "plan.json is damaged" in res.stderr and "Traceback" not in res.stderr, res.stderr
    (broken / "plan.json").write_text(text)
    (broken / "scenario.toml").write_text("speed_factor = 7\n")
    res = _hil("view", str(broken))
    assert res.returncode == 2 and "speed_factor = 7" in res.stderr, res.stderr
    res = _hil("view", str(run_dir), "--port", "70000")
    assert res.returncode == 2 and "--port 70000" in res.stderr, res.stderr


def test_hil_run_view_serves_the_run_live_and_closes_with_it(tmp_path):
    out = tmp_path / "runs"
    port = 18000 + os.getpid() % 2000
    args = [sys.executable, "-m", "hil.cli", "run", "--config", str(CONFIG), "--view", "--view-port", str(port)]
    for o in ("trajectory.kind='circular'", "trajectory.circular_count=6", "faults=[]", "planning.workers=1",
              "calibration.enabled=false", "detector.flats=0", f"planning.cache_dir='{tmp_path / 'cache'}'",
              f"run.output_dir='{out}'", "run.exposure_s=0.1"):
        args += ["--set", o]
    res = subprocess.run(args, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert f"at http://127.0.0.1:{port}" in res.stdout and "following the journal" in res.stdout, res.stdout[-3000:]
    assert "live view closed; replay it with: hil view" in res.stdout
    (d,) = [p for p in out.iterdir() if p.is_dir()]
    records = [json.loads(line) for line in (d / "journal.jsonl").read_text().splitlines()]
    assert records[-1]["type"] == "done"


def test_a_monitor_stop_shows_the_cloud_and_the_closest_point(run_dir, tmp_path):
    """A monitor stop (as the acquisition journals it, with the cloud the monitor wrote) in the view."""
    import open3d as o3d

    from hil.common.journal import Journal
    from hil.reporting.viewer import RunViewer

    live = tmp_path / "stopped"
    shutil.copytree(run_dir, live, ignore=shutil.ignore_patterns("*.tif*"))
    pts = np.random.default_rng(0).uniform(-0.3, 0.3, (500, 3))
    (live / "monitor").mkdir(exist_ok=True)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    assert o3d.io.write_point_cloud(str(live / "monitor" / "stop001.ply"), pcd)
    q = load_plan_file(live / "plan.json").start_q
    with Journal(live / "journal.jsonl") as j:
        j.write("monitor_stop", waypoint=3, reason="object 2.1 cm from link 6", time_s=99.0, q_rest=list(q),
                distance_m=0.021, link=6, point=[0.1, -0.2, 0.05], seen_at_s=98.9)
    viewer = RunViewer(live, port=0, log=lambda s: None)
    viewer.start()
    try:
        nodes = viewer.nodes()
        assert nodes.get("stop_point") == 1 and nodes.get("stop_cloud") == 1, nodes
        assert viewer.handles["stop_cloud"].points.shape == (500, 3)
        assert "monitor stop on the way to way-point 3" in viewer.handles["text"].content
        assert "box mode:** monitor stop" in viewer.handles["text"].content
        viewer.show(len(viewer.frames) - 2)  # the frame before the stop: no stop drawn
        assert "stop_point" not in viewer.nodes() and "stop_cloud" not in viewer.nodes()
    finally:
        viewer.stop()
