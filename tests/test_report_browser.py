"""The report as users see it: the HTML in headless Chromium, the PDF's pages."""

from __future__ import annotations

import base64
import io
import json
import os
import select
import shutil
import subprocess
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from cubli_sysid import report
from cubli_sysid.report.content import ReportContent, Section, Table

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--no-first-run")
LAPTOP = (1366, 768)  # [px], the most common laptop screen


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The demo's files (fast experiment): FRF, fit, experiment, report.html, report.pdf."""
    from cubli_sysid.workflows.demo import run_demo

    res = run_demo(tmp_path_factory.mktemp("demo"), seed=0, fast=True)
    return res.files


# --------------------------------------------------------------------------- Chromium


class DevTools:
    """Chromium driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``:
    JSON messages separated by NUL on file descriptors 3 and 4); no driver needed."""

    def __init__(self, exe: str, user_dir: Path):
        cmd_r, self._w = os.pipe()
        self._r, res_w = os.pipe()
        args = [*FLAGS, f"--user-data-dir={user_dir}", "--remote-debugging-pipe",
                f"--window-size={LAPTOP[0]},{LAPTOP[1]}", "about:blank"]
        self.log = open(user_dir / "chromium.log", "wb")  # noqa: SIM115
        # bash puts the pipe ends on fds 3 and 4 (dash refuses fd numbers above 9)
        self.proc = subprocess.Popen(
            ["bash", "-c", f'exec "$0" "$@" 3<&{cmd_r} 4>&{res_w}', exe, *args],
            stdin=subprocess.DEVNULL, stdout=self.log, stderr=self.log,
            pass_fds=(cmd_r, res_w))
        os.close(cmd_r)
        os.close(res_w)
        self._buf = b""
        self._id = 0
        self.events: list[dict] = []
        self.session: str | None = None

    def _read(self, timeout: float) -> dict:
        end = time.monotonic() + timeout
        while b"\0" not in self._buf:
            left = end - time.monotonic()
            if left <= 0 or not select.select([self._r], [], [], left)[0]:
                raise TimeoutError("no answer from Chromium")
            chunk = os.read(self._r, 1 << 20)
            if not chunk:
                raise RuntimeError("Chromium closed the pipe")
            self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def send(self, method: str, timeout: float = 30.0, **params) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if self.session and not method.startswith("Target."):
            msg["sessionId"] = self.session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        while True:
            m = self._read(timeout)
            if m.get("id") == self._id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m["result"]
            self.events.append(m)

    def wait_event(self, method: str, timeout: float = 30.0) -> dict:
        for m in self.events:
            if m.get("method") == method:
                return m
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self._read(end - time.monotonic())
            self.events.append(m)
            if m.get("method") == method:
                return m
        raise TimeoutError(method)

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout=5)
        except Exception:  # noqa: BLE001 - already gone
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._w)
        os.close(self._r)
        self.log.close()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    exe = next((shutil.which(b) for b in BROWSERS if shutil.which(b)), None)
    if exe is None:
        pytest.skip("no Chromium found (Debian: apt-get install chromium; .ci/run installs it)")
    if shutil.which("bash") is None:
        pytest.skip("bash not found (it starts Chromium with the DevTools pipe)")
    dt = DevTools(exe, tmp_path_factory.mktemp("chromium-profile"))
    try:
        targets = dt.send("Target.getTargets")["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        dt.session = dt.send("Target.attachToTarget", targetId=page["targetId"],
                             flatten=True)["sessionId"]
    except (TimeoutError, RuntimeError, StopIteration) as exc:
        dt.close()
        pytest.skip(f"Chromium did not start headless here: {exc}")
    yield dt
    dt.close()


CHECK_JS = """
Promise.all([...document.images].map(i => i.decode().then(() => true, () => false)))
.then(decoded => JSON.stringify({
  decoded,
  images: [...document.images].map(i => ({alt: i.alt, complete: i.complete,
    naturalWidth: i.naturalWidth, naturalHeight: i.naturalHeight,
    left: i.getBoundingClientRect().left, right: i.getBoundingClientRect().right,
    width: i.getBoundingClientRect().width})),
  figures: document.querySelectorAll('figure').length,
  clientWidth: document.documentElement.clientWidth,
  scrollWidth: document.documentElement.scrollWidth,
  overflowing: [...document.querySelectorAll('table, figure, img, p, h1, h2, nav')]
    .filter(e => e.getBoundingClientRect().right > document.documentElement.clientWidth + 0.5)
    .map(e => e.tagName + '#' + e.id),
}))
"""


def _png(b64: str) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(io.BytesIO(base64.b64decode(b64)), format="png")


def test_html_report_renders_in_chromium_at_laptop_width(browser, demo):
    html_path = demo["report_html"]
    content = report.collect_report(demo["frf"], demo["fit"], demo["experiment_h5"])
    for domain in ("Page", "Runtime", "Log"):
        browser.send(f"{domain}.enable")
    browser.send("Emulation.setDeviceMetricsOverride", width=LAPTOP[0], height=LAPTOP[1],
                 deviceScaleFactor=1, mobile=False)
    browser.send("Emulation.setScrollbarsHidden", hidden=True)
    browser.send("Page.navigate", url=html_path.resolve().as_uri())
    browser.wait_event("Page.loadEventFired")
    res = browser.send("Runtime.evaluate", expression=CHECK_JS, awaitPromise=True,
                       returnByValue=True)
    info = json.loads(res["result"]["value"])
    # every figure of the report is there and decoded: no broken image
    assert info["figures"] == len(content.plots) == len(info["images"]) >= 5
    assert all(info["decoded"])
    for img in info["images"]:
        assert img["complete"] and img["naturalWidth"] > 300 and img["naturalHeight"] > 300
        assert 0 <= img["left"] and img["right"] <= info["clientWidth"] + 0.5, img["alt"]
    # the layout holds at a laptop width: nothing wider than the window
    assert info["scrollWidth"] <= info["clientWidth"], info["overflowing"]
    assert info["overflowing"] == []
    errors = [e for e in browser.events if (
        e.get("method") == "Runtime.exceptionThrown"
        or (e.get("method") == "Runtime.consoleAPICalled"
            and e["params"]["type"] in ("error", "assert"))
        or (e.get("method") == "Log.entryAdded" and e["params"]["entry"]["level"] == "error"))]
    assert errors == []
    # what a user sees: the top of the page, then the first figure, as screenshots
    top = _png(browser.send("Page.captureScreenshot", format="png")["data"])
    assert top.shape[:2] == (LAPTOP[1], LAPTOP[0])
    ink = np.flatnonzero((top[..., :3] < 0.85).any(axis=2).any(axis=0))
    left, right = ink[0], LAPTOP[0] - 1 - ink[-1]
    assert left > 50 and right > 50 and abs(left - right) < 60  # a centred text column
    browser.send("Runtime.evaluate", expression="document.querySelector('figure img')"
                 ".scrollIntoView(); window.scrollBy(0, -10); true")
    time.sleep(0.2)
    fig = _png(browser.send("Page.captureScreenshot", format="png")["data"])[..., :3]
    green = np.all(np.abs(fig - np.array([0x2C, 0xA0, 0x2C]) / 255) < 0.08, axis=2)
    assert green.sum() > 200  # the measured FRF (paper Fig. 8 green) is painted


# --------------------------------------------------------------------------- PDF


def _page_spans(path: Path) -> list[float]:
    """Per page, the share of the text area between the lowest and the highest text
    baseline (the footer excluded), read from the PDF with pypdf."""
    pypdf = pytest.importorskip("pypdf", reason="pypdf (test extra) not installed")
    spans = []
    for page in pypdf.PdfReader(path).pages:
        ys: list[float] = []

        def visit(text, cm, tm, font, size, ys=ys):
            if text.strip():
                ys.append((tm[4] * cm[1] + tm[5] * cm[3] + cm[5]) / 72)  # [in]

        page.extract_text(visitor_text=visit)
        body = [y for y in ys if y > 0.55]  # the footer sits at 0.24 in
        spans.append((max(body) - min(body)) / (11.69 - 1.2) if body else 0.0)
    return spans


def test_demo_pdf_has_no_near_empty_page(demo):
    spans = _page_spans(demo["report_pdf"])
    assert len(spans) >= 6
    assert min(spans[:-1]) > 0.4, spans


def test_reports_state_the_library_versions(demo):
    from importlib.metadata import version

    pypdf = pytest.importorskip("pypdf", reason="pypdf (test extra) not installed")
    wanted = [f"{lib} {version(lib)}" for lib in ("numpy", "scipy", "h5py", "mcap")]
    html = demo["report_html"].read_text(encoding="utf-8")
    pages = pypdf.PdfReader(demo["report_pdf"]).pages
    for w in wanted:
        assert w in html
        assert all(w in page.extract_text() for page in pages), w


def _content(paragraph_lines: int, rows: int, plots: int = 1) -> ReportContent:
    """A report whose first section has a given amount of text, then a page-size figure
    and a small one, then a table."""
    from cubli_sysid.report.content import Plot

    f = np.linspace(0.1, 5, 20)
    fig8 = Plot("fig8", "Fig. 8", "the FRF", "frf", {
        "f": f, "G": np.exp(1j * f), "var_total": np.full(20, 1e-3),
        "var_noise": np.full(20, 1e-3)})
    corr = Plot("corr", "corr", "correlation", "correlation",
                {"names": ["a", "b"], "matrix": np.eye(2)})
    text = " ".join(["word"] * 17 * paragraph_lines)
    table = Table("t", "table", ("k", "v"), tuple((f"item_{i}", str(i)) for i in range(rows)))
    return ReportContent("title", (
        Section("a", "first", (text,), (table,), (fig8,) * plots),
        Section("b", "second", ("short",), (table,), (corr,)),
        Section("c", "last", ("end",))))


@pytest.mark.parametrize("rows", range(0, 160, 7))
def test_every_page_but_the_last_is_filled_whatever_the_text(rows):
    from cubli_sysid.report.render import _MIN_PLOT

    for lines in (1, 9):
        pages = report.pdf_layout(_content(lines, rows))
        fills = [p.fill for p in pages]
        assert min(fills[:-1]) >= 1 - _MIN_PLOT - 1e-9, (rows, lines, fills)
        assert all(f <= 1 + 1e-9 for f in fills)
        assert sum(p.kind == "plot" for p in pages) == 2  # each figure on a page
        texts = [ln.text for p in pages for ln in p.lines]
        assert sum(t.startswith("item_") for t in texts) == 2 * rows  # nothing lost


def test_a_paragraph_is_not_split_and_a_heading_not_left_alone():
    c = _content(6, 58)
    pages = report.pdf_layout(c)
    for p in pages:
        lines = p.lines
        assert not (lines and lines[-1].size == 13)  # no section title at a page's foot
        words = [ln for ln in lines if ln.text.startswith("word")]
        assert len(words) in (0, len(textwrap.wrap(" ".join(["word"] * 17 * 6), 105)))
