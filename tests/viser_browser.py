"""Drive nerfstudio's viser viewer in a headless Chromium through the DevTools protocol (no extra packages).

Used by the ns-viewer tests in ``tests/e2e/test_integration.py``; also runnable by hand against any running viewer, e.g. to take the
README's screenshot::

    ns-viewer --load-config RUN/config.yml --viewer.websocket-port 7007 &
    python tests/viser_browser.py http://localhost:7007 --output-type instance_rgb --screenshot shot.png
    python tests/viser_browser.py --load-config RUN/config.yml --camera 3 --screenshot shot.png  # viewer in-process

Only the standard library and ``websockets`` (a viser dependency) are used: Playwright/Selenium would need a
browser download, which CI machines here cannot do, while Debian's ``chromium`` package is one apt install.
"""

from __future__ import annotations

import argparse
import base64
import inspect
import itertools
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from websockets.sync.client import connect

_LOCAL = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # localhost: no proxies
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_browser() -> Optional[str]:
    """Path of an installed Chromium/Chrome, or None. ``CUES3D_BROWSER`` overrides the search."""
    if os.environ.get("CUES3D_BROWSER"):
        return shutil.which(os.environ["CUES3D_BROWSER"]) or os.environ["CUES3D_BROWSER"]
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


class HeadlessBrowser:
    """One headless Chromium with one page, driven over the DevTools websocket."""

    def __init__(self, width: int = 1400, height: int = 900, binary: Optional[str] = None) -> None:
        binary = binary or find_browser()
        if binary is None:
            raise FileNotFoundError("no chromium/chrome on PATH")
        self._profile = tempfile.mkdtemp(prefix="cues3d-chromium-")
        args = [
            binary, "--headless=new", "--no-sandbox", "--disable-gpu-sandbox", "--no-first-run",
            "--no-default-browser-check", "--disable-dev-shm-usage", f"--user-data-dir={self._profile}",
            # software WebGL: viser draws the render into a three.js canvas
            "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
            f"--window-size={width},{height}", "--remote-debugging-port=0", "about:blank",
        ]
        self._proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = Path(self._profile) / "DevToolsActivePort"
        deadline = time.time() + 60
        while not (port_file.exists() and port_file.read_text().strip()):
            if self._proc.poll() is not None or time.time() > deadline:
                self.close()
                raise RuntimeError(f"{binary} did not start its DevTools server")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        pages = []
        while not pages and time.time() < deadline:
            with _LOCAL.open(f"http://127.0.0.1:{port}/json/list") as resp:
                pages = [t for t in json.load(resp) if t.get("type") == "page"]
            time.sleep(0.1)
        # localhost only: never through an HTTP(S)_PROXY from the environment
        kwargs = {"proxy": None} if "proxy" in inspect.signature(connect).parameters else {}
        self._ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=30, **kwargs).__enter__()
        self._ids = itertools.count(1)
        self.send("Page.enable")
        self.send("Runtime.enable")
        # exact viewport (the window size includes the headless browser's own chrome)
        self.send("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    # -------------------------------------------------------------- protocol
    def send(self, method: str, timeout: float = 60.0, **params: Any) -> Dict[str, Any]:
        msg_id = next(self._ids)
        self._ws.send(json.dumps({"id": msg_id, "method": method, "params": params}))
        deadline = time.time() + timeout
        while True:
            msg = json.loads(self._ws.recv(timeout=max(0.1, deadline - time.time())))
            if msg.get("id") == msg_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def evaluate(self, expression: str) -> Any:
        result = self.send("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"page script failed: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 60.0, interval: float = 0.25) -> Any:
        """Poll a JS expression until it is truthy; return its value (raises TimeoutError)."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(interval)
        raise TimeoutError(f"timed out after {timeout:.0f} s waiting for: {expression}")

    def goto(self, url: str) -> None:
        self.send("Page.navigate", url=url)

    def screenshot(self, path: Path) -> Path:
        data = self.send("Page.captureScreenshot", format="png")["data"]
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        try:
            if hasattr(self, "_ws"):
                self._ws.close()
        finally:
            if self._proc.poll() is None:
                self._proc.terminate()
                try:
                    self._proc.wait(10)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
            shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> "HeadlessBrowser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------- the nerfstudio viewer page
# viser renders each GUI input as a Mantine row: <label for=uuid> beside the input. Dropdowns carry that id;
# text inputs get Mantine's own id instead, so the input is also looked up in the label's row.
_FIND_SELECT = """
(() => {
  const labels = [...document.querySelectorAll('label')].filter(l => l.textContent.trim() === %s);
  for (const l of labels) {
    const row = l.closest('.mantine-Flex-root');
    const input = document.getElementById(l.htmlFor) || (row && row.querySelector('input'));
    if (input) return input;
  }
  return null;
})()
"""


def _select_expr(label: str) -> str:
    return _FIND_SELECT % json.dumps(label)


# The open dropdown's options. Mantine keeps every dropdown's listbox in the DOM (hidden, and not linked to its
# input), so "the open one" is the visible one.
_VISIBLE_OPTIONS = "[...document.querySelectorAll('[role=option]')].filter(e => e.offsetParent !== null)"


def _open_dropdown(browser: HeadlessBrowser, label: str) -> None:
    browser.evaluate(f"(() => {{ const i = {_select_expr(label)}; i.focus(); i.click(); }})()")


def open_viewer(browser: HeadlessBrowser, url: str, timeout: float = 120.0) -> None:
    """Load the viewer and wait until the server has sent its GUI (the "Output type" dropdown exists)."""
    browser.goto(url)
    # The dropdown reads "not set" until the first render has told the GUI which outputs the model has.
    browser.wait_for(f"(() => {{ const i = {_select_expr('Output type')}; return !!i && i.value !== 'not set'; }})()",
                     timeout=timeout)


def click_button(browser: HeadlessBrowser, text: str, timeout: float = 30.0) -> None:
    browser.wait_for(f"(() => {{ const b = [...document.querySelectorAll('button')]"
                     f".find(e => e.textContent.trim() === {json.dumps(text)}); if (b) b.click(); return !!b; }})()",
                     timeout=timeout)


def reset_scroll(browser: HeadlessBrowser) -> None:
    """Blur the focused input and scroll every panel back to its origin (focusing an input scrolls the panel)."""
    browser.evaluate("(() => { document.activeElement && document.activeElement.blur();"
                     " for (const e of document.querySelectorAll('*')) { if (e.scrollLeft) e.scrollLeft = 0; } })()")


def click_canvas(browser: HeadlessBrowser, fx: float, fy: float) -> None:
    """A real mouse click (press + release, no drag) at a fraction (fx, fy) of the 3D canvas."""
    x, y = browser.evaluate(
        "(() => { const c = [...document.querySelectorAll('canvas')].sort((a, b) =>"
        " b.clientWidth * b.clientHeight - a.clientWidth * a.clientHeight)[0].getBoundingClientRect();"
        f" return [c.left + {fx} * c.width, c.top + {fy} * c.height]; }})()")
    for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
        browser.send("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left" if kind != "mouseMoved" else "none",
                     buttons=1 if kind == "mousePressed" else 0, clickCount=1)


def panel_text(browser: HeadlessBrowser, label: str) -> Optional[str]:
    """Value of the text input labelled ``label`` (e.g. the Cues3D "Selected" field)."""
    return browser.evaluate(f"(() => {{ const i = {_select_expr(label)}; return i ? i.value : null; }})()")


def select_instance_at(browser: HeadlessBrowser, fx: float, fy: float, timeout: float = 120.0) -> str:
    """The Cues3D viewer controls as a user works them: arm "Select instance", click the canvas at (fx, fy),
    wait for the "Selected" field to change from "none"; returns its text (e.g. "#2 table (p=0.96)")."""
    click_button(browser, "Select instance (then click the scene)")
    time.sleep(1.0)  # the server registers the pointer callback; the client then arms click events
    click_canvas(browser, fx, fy)
    return browser.wait_for(f"(() => {{ const v = {_select_expr('Selected')}.value; return v !== 'none' && v; }})()",
                            timeout=timeout)


def render_resolution(browser: HeadlessBrowser) -> Optional[Tuple[int, int]]:
    """(width, height) of the last image the server sent, from the panel's "Resolution: WxHpx" line."""
    found = browser.evaluate("(document.body.innerText.match(/Resolution: (\\d+)x(\\d+)px/) || []).slice(1)")
    return (int(found[0]), int(found[1])) if found else None


def wait_for_render(browser: HeadlessBrowser, min_width: int, timeout: float = 600.0) -> Tuple[int, int]:
    """Wait for the full-resolution ("static") render, which follows the quick low-resolution one."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        res = render_resolution(browser)
        if res and res[0] >= min_width:
            return res
        time.sleep(1.0)
    raise TimeoutError(f"no render of width >= {min_width} within {timeout:.0f} s (last: {render_resolution(browser)})")


def dropdown_options(browser: HeadlessBrowser, label: str = "Output type", timeout: float = 30.0) -> List[str]:
    """Open the dropdown, read its options, close it again."""
    _open_dropdown(browser, label)
    options = browser.wait_for(f"(() => {{ const o = {_VISIBLE_OPTIONS}.map(e => e.textContent.trim());"
                               " return o.length ? o : null; })()", timeout=timeout)
    browser.evaluate("document.activeElement && document.activeElement.blur()")
    browser.send("Input.dispatchKeyEvent", type="keyDown", key="Escape", code="Escape", windowsVirtualKeyCode=27)
    browser.send("Input.dispatchKeyEvent", type="keyUp", key="Escape", code="Escape", windowsVirtualKeyCode=27)
    return options


def choose_option(browser: HeadlessBrowser, option: str, label: str = "Output type", timeout: float = 30.0) -> None:
    """Pick ``option`` in the dropdown the way a user does (open it, click the option) and wait for the value."""
    _open_dropdown(browser, label)
    browser.wait_for(
        f"(() => {{ const o = {_VISIBLE_OPTIONS}.find(e => e.textContent.trim() === {json.dumps(option)});"
        " if (!o) return false;"
        " for (const t of ['mousedown', 'mouseup', 'click'])"
        "   o.dispatchEvent(new MouseEvent(t, {bubbles: true, cancelable: true}));"
        " return true; })()", timeout=timeout)
    browser.wait_for(f"{_select_expr(label)}.value === {json.dumps(option)}", timeout=timeout)


def serve_viewer(load_config: Path, port: int, camera_index: Optional[int] = None) -> str:
    """Start nerfstudio's viewer (what ``ns-viewer --load-config`` runs) in a daemon thread of this process.

    With ``camera_index`` every browser that connects is put at that training camera, exactly what clicking
    its frustum in the viewer does; ns-viewer itself has no option for an initial camera, and a headless
    browser cannot aim a click at a frustum it cannot see. Returns the viewer URL.
    """
    import threading

    from nerfstudio.scripts.viewer.run_viewer import RunViewer, ViewerConfigWithoutNumRays
    from nerfstudio.viewer.viewer import Viewer

    if camera_index is not None:
        handle_new_client = Viewer.handle_new_client

        def at_camera(self, client) -> None:
            handle_new_client(self, client)
            frustum = self.camera_handles[sorted(self.camera_handles)[camera_index]]
            with client.atomic():
                client.camera.position = frustum.position
                client.camera.wxyz = frustum.wxyz

        Viewer.handle_new_client = at_camera
    run = RunViewer(load_config=Path(load_config), viewer=ViewerConfigWithoutNumRays(websocket_port=port))
    threading.Thread(target=run.main, daemon=True).start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 600
    while time.time() < deadline:  # loading the checkpoint takes a while on CPU
        try:
            _LOCAL.open(url, timeout=2).close()
            return url
        except OSError:
            time.sleep(1)
    raise TimeoutError(f"viewer did not come up on {url}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("url", nargs="?", help="URL of a running viewer, e.g. http://localhost:7007")
    parser.add_argument("--load-config", type=Path, help="instead of a URL: start the viewer on RUN/config.yml here")
    parser.add_argument("--port", type=int, default=7007, help="viewer port with --load-config")
    parser.add_argument("--camera", type=int, default=None, help="with --load-config: view from this training camera")
    parser.add_argument("--output-type", default="instance_rgb", help="entry of the 'Output type' dropdown to show")
    parser.add_argument("--screenshot", type=Path, default=Path("viewer.png"), help="PNG to write")
    parser.add_argument("--min-width", type=int, default=256, help="wait for a render at least this many pixels wide")
    parser.add_argument("--settle", type=float, default=2.0, help="seconds to wait after that render before the shot")
    parser.add_argument("--click", type=float, nargs=2, metavar=("FX", "FY"),
                        help="select the instance at this fraction of the canvas with the Cues3D controls")
    parser.add_argument("--width", type=int, default=1400)
    parser.add_argument("--height", type=int, default=900)
    args = parser.parse_args()
    if (args.url is None) == (args.load_config is None):
        parser.error("give either a viewer URL or --load-config")
    url = args.url or serve_viewer(args.load_config, args.port, args.camera)
    with HeadlessBrowser(args.width, args.height) as browser:
        open_viewer(browser, url)
        print("Output type options:", ", ".join(dropdown_options(browser)))
        click_button(browser, "Hide Train Cams")
        choose_option(browser, args.output_type)
        reset_scroll(browser)
        print("render", wait_for_render(browser, args.min_width))
        if args.click:
            print("Selected:", select_instance_at(browser, *args.click))
            time.sleep(1.0)
            print("render", wait_for_render(browser, args.min_width))
            reset_scroll(browser)
        time.sleep(args.settle)
        print("wrote", browser.screenshot(args.screenshot))


if __name__ == "__main__":
    main()
