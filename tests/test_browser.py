"""A recording of ``cw-marl inspect`` opened in a real browser: Rerun's web viewer (``rerun --serve-web`` on
127.0.0.1) in headless Chromium, driven by Playwright. The other tests read ``.rrd`` files back with the SDK;
this one checks that the viewer a user opens loads the file and draws it.

Checks, from the page's Rerun handle (``window._handle``, set by the web viewer's ``index.html`` once the app
has started):

- ``has_panicked()`` stays false throughout;
- ``viewer_state()`` (the Viewer Control API's encoded ``GetStateResponse``) says: viewer version = the SDK's,
  the active recording is this one (``about:recording?app_id=cw-marl&recording_id=threshold-episode-0``), its
  ``slot`` timeline spans the episode's slots, and the views are those of the recording's default blueprint;
- ``save_recording()`` (the viewer's active recording encoded as RRD) reads back with the SDK as this
  recording: the same ids, entity paths and belief values as the file ``cw-marl inspect`` wrote;
- a click on the time strip moves the viewer's time cursor (read back from ``viewer_state()``) to a slot where
  the UAV is in flight; the screenshot there (in the test's folder, and at ``$CW_MARL_SCREENSHOT`` where
  set: ``CW_MARL_SCREENSHOT=docs/figures/episode_viewer.png`` refreshes the README's picture) has the UAV
  drawn in its colour (WebGL on SwiftShader).

The browser is Debian's ``chromium`` (``make browser`` installs it where it is absent; ``$CW_MARL_CHROMIUM``
names another); Playwright's own browser download is not used. Every request that leaves 127.0.0.1 is
refused, so the test needs no network.
"""

from __future__ import annotations

import base64
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote, urlsplit

import numpy as np
import pytest
from helpers import rerun_binary

ROOT = Path(__file__).resolve().parents[1]
#: where the screenshot goes besides the test's own folder: ``$CW_MARL_SCREENSHOT`` (e.g. to refresh
#: docs/figures/episode_viewer.png); unset, the test writes nothing outside tmp_path
SCREENSHOT_COPY = os.environ.get("CW_MARL_SCREENSHOT")
VIEWPORT = {"width": 1600, "height": 900}
TIME_STRIP_Y = VIEWPORT["height"] - 14  # the collapsed time panel's strip, at the bottom of the page
CHROMIUM_FLAGS = [
    "--no-sandbox",                 # root in a container
    "--enable-unsafe-swiftshader",  # software WebGL: no GPU here; WebGPU finds no adapter, the viewer uses WebGL
    "--use-angle=swiftshader",
    "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--disable-dev-shm-usage",
]
START_TIMEOUT_S = 120.0  # wasm start and shader compilation on a software rasterizer, 2 shared cores


def chromium_path() -> str | None:
    """``$CW_MARL_CHROMIUM``, else Debian's ``/usr/bin/chromium``, else ``chromium`` on PATH."""
    for candidate in (os.environ.get("CW_MARL_CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium"),
                      shutil.which("chromium-browser")):
        if candidate and os.access(candidate, os.X_OK):
            return candidate
    return None


def protobuf_fields(data: bytes) -> list[tuple[int, int | bytes]]:
    """One level of a protobuf message: ``(field number, value)`` in order; varints as ints, everything else
    as its bytes. Raises ``ValueError`` on bytes that are not a message."""
    out: list[tuple[int, int | bytes]] = []
    i, n = 0, len(data)

    def varint() -> int:
        nonlocal i
        shift = value = 0
        while True:
            if i >= n:
                raise ValueError("truncated varint")
            byte = data[i]
            i += 1
            value |= (byte & 0x7F) << shift
            if byte < 0x80:
                return value
            shift += 7

    while i < n:
        key = varint()
        number, wire = key >> 3, key & 7
        if number == 0:
            raise ValueError("field number 0")
        if wire == 0:
            out.append((number, varint()))
            continue
        size = {1: 8, 5: 4}.get(wire) or (varint() if wire == 2 else None)
        if size is None or i + size > n:
            raise ValueError(f"bad field {number} (wire type {wire})")
        out.append((number, data[i:i + size]))
        i += size
    return out


def field(data: bytes, number: int, default=None):
    values = [v for k, v in protobuf_fields(data) if k == number]
    return values[-1] if values else default


def repeated(data: bytes, number: int) -> list:
    return [v for k, v in protobuf_fields(data) if k == number]


@dataclass
class RecordingState:
    store_id: str
    location: str
    timelines: dict[str, tuple[int, int]]  # name -> (first, last) time
    current_timeline: str | None
    current_time: int | None


@dataclass
class ViewerState:
    location: str
    active_store_id: str
    recordings: list[RecordingState]
    views: list[tuple[str, str, str]]  # (class, name, origin)
    viewer_version: str


def decode_viewer_state(data: bytes) -> ViewerState:
    """``window._handle.viewer_state()``: the Viewer Control API's ``GetStateResponse``. The field names are
    those of its canonical JSON (``rerun.experimental._viewer_client._viewer_state_from_json``), the numbers as
    Rerun 0.41's web viewer encodes them (read off its output). proto3 leaves out a field at its default
    (0, ""), hence the defaults here."""
    def text(b: bytes) -> str:
        return b.decode("utf-8")

    recordings = []
    for rec in repeated(data, 3):
        timelines = {}
        for tl in repeated(rec, 2):
            rng = field(tl, 3, b"")
            timelines[text(field(field(tl, 1, b""), 1, b""))] = (field(rng, 1, 0), field(rng, 2, 0))
        cursor = field(rec, 3)
        recordings.append(RecordingState(
            store_id=text(field(rec, 1, b"")), location=text(field(rec, 4, b"")), timelines=timelines,
            current_timeline=None if cursor is None else text(field(field(cursor, 1, b""), 1, b"")),
            current_time=None if cursor is None or field(cursor, 3) is None else field(field(cursor, 3), 1, 0)))
    views = [(text(field(v, 2, b"")), text(field(v, 3, b"")), text(field(v, 4, b""))) for v in repeated(data, 5)]
    return ViewerState(location=text(field(data, 1, b"")), active_store_id=text(field(data, 2, b"")),
                       recordings=recordings, views=views, viewer_version=text(field(data, 6, b"")))


@contextmanager
def served(rrd: Path, log: Path) -> Iterator[tuple[int, int]]:
    """``rerun --serve-web`` on 127.0.0.1, ports picked by the OS (0), read from its log; yields the web
    viewer's port and the gRPC port that serves the file. The ``rerun`` script starts a child binary, so the
    whole process group is stopped."""
    with log.open("w") as log_file:
        proc = subprocess.Popen([rerun_binary(), "--serve-web", "--bind", "127.0.0.1", "--port", "0",
                                 "--web-viewer-port", "0", "--hide-welcome-screen", str(rrd)],
                                stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True,
                                env={**os.environ, "NO_COLOR": "1"})
    try:
        deadline = time.monotonic() + 60
        web = grpc = None
        while web is None or grpc is None:
            text = log.read_text(errors="replace")
            web = re.search(r"Hosting a web-viewer at http://127\.0\.0\.1:(\d+)", text)
            grpc = re.search(r"Listening for gRPC connections on 127\.0\.0\.1:(\d+)", text)
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"rerun --serve-web did not start (exit {proc.poll()}):\n{text}")
            time.sleep(0.1)
        yield int(web.group(1)), int(grpc.group(1))
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


def wait_for(page, condition, what: str, timeout_s: float = START_TIMEOUT_S):
    """Poll ``condition()`` (None while not there yet) and the handle's panic flag until it gives a value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if page.evaluate("() => window._handle !== undefined && window._handle.has_panicked()"):
            pytest.fail(f"the Rerun web viewer panicked: {page.evaluate('() => window._handle.panic_message()')}")
        value = condition()
        if value is not None:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.5)


def handle_bytes(page, method: str) -> bytes:
    """``window._handle.METHOD()`` (a ``Uint8Array``) as bytes, through base64."""
    b64 = page.evaluate("""(m) => { const a = window._handle[m](); let s = "";
        for (let i = 0; i < a.length; i += 0x8000) s += String.fromCharCode.apply(null, a.subarray(i, i + 0x8000));
        return btoa(s); }""", method)
    return base64.b64decode(b64)


def column(rrd: Path, entity: str, component: str) -> tuple[list, list]:
    """``(slots, values)`` of one component of one entity, by slot (slots empty for a static one)."""
    from rerun.chunk import RrdReader

    slots, values = [], []
    for chunk in RrdReader(str(rrd)).stream().filter(content=entity, components=component):
        batch = chunk.to_record_batch()
        values += batch.column(component).to_pylist()
        slots += batch.column("slot").to_pylist() if "slot" in batch.schema.names else [None] * batch.num_rows
    order = sorted(range(len(values)), key=lambda i: -1 if slots[i] is None else slots[i])
    return [slots[i] for i in order], [values[i] for i in order]


def in_flight_slot(rrd: Path) -> int:
    """The slot nearest the middle of the episode at which the UAV is between two users (for the picture)."""
    _, (users,) = column(rrd, "/world/users", "Points2D:positions")
    slots, uav = column(rrd, "/world/uav", "Points2D:positions")
    users, uav = np.asarray(users), np.asarray([u[0] for u in uav])
    away = np.linalg.norm(uav[:, None, :] - users[None, :, :], axis=2).min(axis=1) > 1e-3
    assert away.any(), "the UAV never flies in this episode"
    flying = np.asarray(slots)[away]
    return int(flying[np.argmin(np.abs(flying - len(slots) / 2))])


@pytest.mark.slow
def test_inspect_recording_opens_in_headless_chromium(tmp_path):
    exe = chromium_path()
    if exe is None:
        pytest.skip("no Chromium: /usr/bin/chromium is absent and `make browser` (apt-get install -y chromium) "
                    "could not install it; set CW_MARL_CHROMIUM to a Chromium binary")
    sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright's Python package is in the dev extra: "
                                   "pip install -e '.[dev]'")
    import rerun
    from rerun.chunk import RrdReader

    rrd = tmp_path / "thr8.rrd"
    cli = Path(sys.executable).parent / "cw-marl"
    subprocess.run([str(cli), "inspect", "--policy", "threshold", "--topology", "ring", "--n-users", "8",
                    "--episodes", "1", "--seed", "0", "--out", str(rrd)], check=True, capture_output=True,
                   timeout=300)
    (source,) = RrdReader(str(rrd)).recordings()
    n_slots = len(column(rrd, "/reward", "Scalars:scalars")[0])
    source_paths = set(RrdReader(str(rrd)).store().schema().entity_paths())

    blocked: list[str] = []
    errors: list[str] = []

    def only_loopback(route) -> None:
        if urlsplit(route.request.url).hostname == "127.0.0.1":
            route.continue_()
        else:
            blocked.append(route.request.url)
            route.abort()

    when = in_flight_slot(rrd)
    with served(rrd, tmp_path / "rerun.log") as (web_port, grpc_port), sync_api.sync_playwright() as pw:
        source_url = quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
        context = pw.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=exe, headless=True, args=CHROMIUM_FLAGS,
            viewport=VIEWPORT, device_scale_factor=1)
        try:
            context.route("**/*", only_loopback)
            page = context.pages[0] if context.pages else context.new_page()
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"http://127.0.0.1:{web_port}/?url={source_url}")
            wait_for(page, lambda: True if page.evaluate("() => window._handle !== undefined") else None,
                     "the viewer to start (window._handle)")

            def state() -> ViewerState:
                return decode_viewer_state(handle_bytes(page, "viewer_state"))

            def loaded() -> ViewerState | None:
                st = state()
                return st if st.recordings and "slot" in st.recordings[0].timelines and st.views else None

            st = wait_for(page, loaded, f"the viewer to load recording {source.recording_id!r}")
            assert st.viewer_version == rerun.__version__
            assert st.location == st.recordings[0].location == (
                f"about:recording?app_id={source.application_id}&recording_id={source.recording_id}")
            assert st.active_store_id == st.recordings[0].store_id
            assert source.recording_id in st.active_store_id and len(st.recordings) == 1
            assert st.recordings[0].timelines["slot"] == (0, n_slots - 1)
            assert st.recordings[0].current_timeline == "slot"
            # the default blueprint of cw_marl/viz/episode_recording.py, not views the viewer made up
            assert sorted(origin for _, _, origin in st.views) == ["/belief", "/decisions", "/return", "/reward",
                                                                  "/world"]
            assert {cls for cls, _, _ in st.views} == {"2D", "TimeSeries", "TextLog"}

            # The viewer streams the file in: its /belief timeline can be whole while other entities are still
            # arriving (seen on loaded cores), so save until the copy holds every entity of the file or time runs out.
            viewer_copy = tmp_path / "from_viewer.rrd"

            def saved_whole() -> RrdReader | None:
                viewer_copy.write_bytes(handle_bytes(page, "save_recording"))
                reader = RrdReader(str(viewer_copy))
                return reader if source_paths <= set(reader.store().schema().entity_paths()) else None

            reader = wait_for(page, saved_whole, f"the viewer to hold every entity of {sorted(source_paths)}")
            assert [(r.application_id, r.recording_id) for r in reader.recordings() if r.kind == "recording"] == [
                (source.application_id, source.recording_id)]
            slots, belief = column(viewer_copy, "/belief", "Scalars:scalars")
            assert (slots, belief) == column(rrd, "/belief", "Scalars:scalars") and len(slots) == n_slots

            # For the picture: the time cursor onto a slot where the UAV is in flight, by clicking on the
            # (collapsed) time panel's strip; two clicks calibrate pixels to slots, the viewer says where it is.
            def click_time(x: float) -> int:
                page.mouse.click(x, TIME_STRIP_Y)
                page.wait_for_timeout(500)
                return state().recordings[0].current_time or 0

            xa, xb = 0.25 * VIEWPORT["width"], 0.85 * VIEWPORT["width"]
            ta, tb = click_time(xa), click_time(xb)
            assert tb > ta, f"clicks on the time strip at y = {TIME_STRIP_Y} moved the time cursor to {ta}, {tb}"
            x, now = xa + (when - ta) * (xb - xa) / (tb - ta), None
            for _ in range(4):
                now = click_time(x)
                if now == when:
                    break
                x += (when - now) * (xb - xa) / (tb - ta)
            assert now == when, f"could not put the time cursor on slot {when} (it is on {now})"
            page.mouse.move(VIEWPORT["width"] * 0.75, 16)  # off the views: no hover highlight in the picture

            # The viewer is paused (the blueprint's time panel): wait until two frames in a row are the same.
            previous, shot = None, b""
            deadline = time.monotonic() + 60
            while shot != previous and time.monotonic() < deadline:
                page.wait_for_timeout(1000)
                previous, shot = shot, page.screenshot()
            assert not page.evaluate("() => window._handle.has_panicked()")
        finally:
            context.close()
    SCREENSHOT = tmp_path / "episode_viewer.png"
    SCREENSHOT.write_bytes(shot)
    if SCREENSHOT_COPY:
        Path(SCREENSHOT_COPY).write_bytes(shot)
    assert not errors, errors

    from PIL import Image

    rgb = np.asarray(Image.open(SCREENSHOT).convert("RGB")).astype(int)
    assert rgb.shape[:2] == (VIEWPORT["height"], VIEWPORT["width"])
    # the UAV: a red disc (shaded, so a range of reds), and nothing else on the page is that red
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    ys, xs = np.nonzero((r > 150) & (g < 90) & (b < 90))
    assert len(xs) > 100, f"the UAV ({len(xs)} red pixels) is not drawn in {SCREENSHOT}"
    assert np.ptp(xs) < 80 and np.ptp(ys) < 80, f"red outside the UAV's disc in {SCREENSHOT}"
