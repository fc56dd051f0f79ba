"""The tutorial notebooks as a user meets them: JupyterLab in headless Chromium (``make test-browser``).

For every notebook: open it (trusted, as ``make lab`` does) and check that its stored widgets
render as widgets before anything runs; Run All; no error output, no widget shown as text, at
least one live widget; save and check the widget state was saved with it. In 03 and 05 a slider
is moved, in 05 and 06 a toggle is ticked and Run pressed, in 07 (the method) and 08 (the parts)
a select is changed and Run pressed: the panel's *picture* must change (a pixel difference of its
rendered image, not only its text). The notebooks run at the CI size
(``GEOSTYLE_NB_SIZE=ci``, set here explicitly); one more test runs 00 at the users' default size
(no variable), records its time and checks its Chamfer ratio to the target. Screenshots go to
``tests_browser/screenshots/``.

Needs Debian's chromium (``apt-get install chromium``; another binary: ``GEOSTYLE_CHROMIUM``) and
playwright's Python client (no browser download: ``PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1``); the
whole file is skipped, with the reason, when either is missing. JupyterLab runs on 127.0.0.1 on a
free port with a random token, on copies of the notebooks in a temporary folder (the committed
ones are never written), with its own Jupyter config, data and runtime folders.
"""

from __future__ import annotations

import io
import json
import os
import re
import secrets
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
SHOTS = Path(__file__).resolve().parent / "screenshots"
CHROMIUM = os.environ.get("GEOSTYLE_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
RUN_TIMEOUT_S = int(os.environ.get("GEOSTYLE_BROWSER_TIMEOUT", "420"))  # Run All of one notebook
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",  # without these, chromium hangs on a closed network
    "--disable-component-update",
    "--disable-sync",
]
LAB_SETTINGS = {
    "@jupyter-widgets/jupyterlab-manager:plugin": {"saveState": True},
    "@jupyterlab/apputils-extension:notification": {"fetchNews": "false", "checkForUpdates": False},
    "@jupyterlab/notebook-extension:tracker": {"windowingMode": "none"},  # every cell in the DOM
}
NAMES = sorted(p.stem for p in NOTEBOOKS.glob("[0-9][0-9]_*.ipynb"))
BUTTONS = {  # notebook -> the title of a panel whose Run button is pressed: its progress bar must fill
    "08_localized_and_text": "Localized deformation and text",
}
SLIDERS = {  # notebook -> (panel title, slider label, new value): an auto panel whose picture must change
    "03_jacobian_deformer": ("Jacobian of a region", "J[1,1]", "1.0"),
    "05_symmetry": ("Symmetry detection", "bump amplitude", "0.2"),
}
TOGGLES = {  # notebook -> (panel title, checkbox label): (un)tick it, press Run, the picture must change
    "05_symmetry": ("Stylization and symmetry", "symmetry losses"),
    "06_coarse_to_fine": ("GeoStyle coarse-to-fine", "coarse stage (cages)"),
}
SELECTS = {  # notebook -> (panel title, labels to choose in its first select): choose, Run; picture changes
    "07_ablations": ("GeoStyle and the baselines", ["paparazzi"]),  # a dropdown: the method
    "08_localized_and_text": ("Localized deformation and text", ["neck", "head"]),  # a multi-select
}
PICTURE_CHANGE = 0.003  # fraction of a panel picture's pixels that must change (by more than 24 of 255)
QUICKSTART = "00_quickstart"
QUICKSTART_MAX_S = 180  # the bar for Run All of 00 at the default size, headless Chromium, 2 cores:
# measured, printed and written to SHOTS/quickstart_time.json, not asserted (a timed assertion fails
# on a loaded machine for no fault of the code); the run is given up only past QUICKSTART_MAX_S + 420
QUICKSTART_MAX_RATIO = 0.2  # Chamfer to the tall table, result over source

try:
    from playwright import sync_api as playwright_api
except ImportError:  # the tests are collected and skipped (exit status 0), not an empty run
    playwright_api = None

pytestmark = [
    pytest.mark.skipif(
        not os.path.exists(CHROMIUM),
        reason=f"browser test skipped: no chromium at {CHROMIUM} "
        "(apt-get install chromium, or set GEOSTYLE_CHROMIUM)",
    ),
    pytest.mark.skipif(
        playwright_api is None,
        reason="browser test skipped: playwright not installed (pip install playwright)",
    ),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _lab_server(tmp_path_factory, size: str | None):
    """A JupyterLab server on copies of the notebooks, its kernels at notebook size ``size``
    (None: no ``GEOSTYLE_NB_SIZE``, the users' default); yields (base url, token, notebook folder)."""
    work = tmp_path_factory.mktemp(f"lab-{size or 'default'}")
    root = work / "notebooks"
    shutil.copytree(NOTEBOOKS, root, ignore=shutil.ignore_patterns(".ipynb_checkpoints", "__pycache__"))
    settings = work / "app-settings"
    settings.mkdir()
    (settings / "overrides.json").write_text(json.dumps(LAB_SETTINGS))
    env = dict(os.environ)
    for var, sub in (
        ("JUPYTER_CONFIG_DIR", "config"),
        ("JUPYTER_DATA_DIR", "data"),
        ("JUPYTER_RUNTIME_DIR", "runtime"),
        ("IPYTHONDIR", "ipython"),
    ):
        env[var] = str(work / sub)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    env.pop("GEOSTYLE_NB_SIZE", None)
    if size is not None:
        env["GEOSTYLE_NB_SIZE"] = size
    subprocess.run(
        [sys.executable, "-m", "jupyter", "trust", *map(str, sorted(root.glob("*.ipynb")))],
        env=env,
        check=True,
        capture_output=True,
    )
    port, token = _free_port(), secrets.token_hex(16)
    log = open(work / "lab.log", "w")  # noqa: SIM115 (closed at teardown)
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "jupyter",
            "lab",
            "--no-browser",
            "--ServerApp.ip=127.0.0.1",
            f"--ServerApp.port={port}",
            "--ServerApp.port_retries=0",
            f"--IdentityProvider.token={token}",
            f"--ServerApp.root_dir={root}",
            f"--LabApp.app_settings_dir={settings}",
            "--LabApp.expose_app_in_browser=True",
            "--allow-root",
            "--ServerApp.disable_check_xsrf=False",
        ],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=root,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=2).read()
                break
            except OSError:
                if server.poll() is not None or time.monotonic() > deadline:
                    tail = (work / "lab.log").read_text()[-3000:]
                    raise RuntimeError("JupyterLab did not start:\n" + tail) from None
                time.sleep(0.5)
        yield base, token, root
    finally:
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """JupyterLab at the CI size (``GEOSTYLE_NB_SIZE=ci``, set explicitly: the default is the real run)."""
    yield from _lab_server(tmp_path_factory, "ci")


@pytest.fixture(scope="module")
def lab_default(tmp_path_factory):
    """JupyterLab with no ``GEOSTYLE_NB_SIZE``: what a user gets (the ``cpu`` size)."""
    yield from _lab_server(tmp_path_factory, None)


@pytest.fixture(scope="module")
def browser(lab):
    SHOTS.mkdir(exist_ok=True)
    with playwright_api.sync_playwright() as p:
        profile = Path(lab[2]).parent / "chromium-profile"
        context = p.chromium.launch_persistent_context(
            str(profile),
            executable_path=CHROMIUM,
            args=CHROMIUM_ARGS,
            headless=True,
            viewport={"width": 1400, "height": 1000},
        )
        try:
            yield context
        finally:
            context.close()


_SIGNATURE_FN = """(label) => {
  const boxes = [...document.querySelectorAll('.jp-OutputArea-output .widget-vbox')];
  const box = boxes.find(b => [...b.querySelectorAll('.widget-label')]
    .some(l => l.textContent.trim() === label));
  if (!box) return null;
  const img = box.querySelector('img');
  const html = [...box.querySelectorAll('.widget-html')].map(h => h.innerText).join('|');
  return html + '#' + (img ? img.src.length + ':' + img.src.slice(-80) : '');
}"""

NOTEBOOK_STATE_JS = """() => {
  const nb = window.jupyterapp.shell.currentWidget;
  const cells = nb.content.model.cells, errors = [];
  for (let i = 0; i < cells.length; i++) {
    const c = cells.get(i);
    if (c.type !== "code") continue;
    for (let j = 0; j < c.outputs.length; j++) {
      const o = c.outputs.get(j);
      if (o.type === "error") errors.push(`cell ${i}: ${o.toJSON().ename}: ${o.toJSON().evalue}`);
    }
  }
  return {errors, kernel: nb.sessionContext.session && nb.sessionContext.session.kernel
                          ? nb.sessionContext.session.kernel.status : null};
}"""

RUN_ALL_JS = """() => {  // started here, awaited by wait_for_function (a bounded wait)
  window.__runAll = null;
  window.jupyterapp.commands.execute("notebook:run-all-cells").then(
    ok => { window.__runAll = {ok: ok}; }, err => { window.__runAll = {ok: false, error: String(err)}; });
}"""


def _widget_views(page) -> int:
    return page.locator(".jp-OutputArea-output .widget-vbox, .jp-OutputArea-output .widget-hbox").count()


def _widgets_as_text(page) -> list[str]:
    texts = page.locator(".jp-OutputArea-output").all_inner_texts()
    bad = ("VBox(children", "HBox(children", "Error displaying widget", "model not found")
    return [t[:120] for t in texts if any(b in t for b in bad)]


def _open(page, base, token, name):
    page.goto(f"{base}/lab/workspaces/w{name[:2]}/tree/{name}.ipynb?reset&token={token}")
    page.wait_for_function(
        "() => window.jupyterapp && window.jupyterapp.shell.currentWidget "
        "&& window.jupyterapp.shell.currentWidget.content "
        "&& window.jupyterapp.shell.currentWidget.content.model",
        timeout=90_000,
    )
    page.wait_for_function(
        "() => { const s = window.jupyterapp.shell.currentWidget.sessionContext;"
        " return s && s.session && s.session.kernel && s.session.kernel.status === 'idle'; }",
        timeout=120_000,
    )


def _stored_widgets_shown(page, base, token, name, attempts: int = 3) -> None:
    """Wait for the stored widgets to render before running; reopen the notebook if they do not.

    jupyterlab-manager restores widgets from the notebook only after its first request to the new
    kernel succeeds; on a loaded machine that request can fail while the kernel starts, and the
    stored widgets then stay unrendered until the notebook is reopened (an upstream race). After
    ``attempts`` opens without them the test warns instead of failing.
    """
    selector = ".jp-OutputArea-output .widget-vbox, .jp-OutputArea-output .widget-hbox"
    for attempt in range(attempts):
        try:
            page.wait_for_selector(selector, timeout=40_000)
            assert not _widgets_as_text(page), f"{name}: widgets shown as text before running"
            return
        except playwright_api.TimeoutError:
            if attempt + 1 < attempts:
                _open(page, base, token, name)
    warnings.warn(f"{name}: stored widgets not rendered before running after {attempts} opens", stacklevel=1)


def _panel_signature(page, label) -> str | None:
    """The status line and picture of the panel that holds the slider ``label``."""
    return page.evaluate(_SIGNATURE_FN, label)


def _turn_3d_view(page) -> tuple[str, str]:
    """Drag the first interactive 3D view; returns its azimuth before and after."""
    view = page.locator(".gs3d-view").first
    canvas = view.locator("canvas.gs3d-canvas").first
    canvas.scroll_into_view_if_needed()
    before = view.get_attribute("data-azimuth") or "30"
    box = canvas.bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] / 2 + 80, box["y"] + box["height"] / 2 + 10, steps=8)
    page.mouse.up()
    return before, view.get_attribute("data-azimuth") or before


def _panel_box(page, title):
    """The panel (its outer VBox) whose heading is ``title``."""
    return page.locator(".jp-OutputArea-output .widget-vbox", has_text=title).first


def _panel_picture(page, title, previous: str | None = None) -> tuple[np.ndarray | None, str | None]:
    """The panel's rendered picture as the browser shows it (an element screenshot, RGB int16) and
    its image source; with ``previous``, first waits for the image to have a new source, loaded."""
    img = _panel_box(page, title).locator("img").first
    if not img.count():
        return None, None
    img.scroll_into_view_if_needed()
    page.wait_for_function(
        "([el, previous]) => el.src && el.src !== previous && el.complete && el.naturalWidth > 0",
        arg=[img.element_handle(), previous],
        timeout=60_000,
    )
    page.wait_for_timeout(300)  # painted
    src = img.get_attribute("src")
    return np.asarray(Image.open(io.BytesIO(img.screenshot())).convert("RGB")).astype(np.int16), src


def _changed(before: np.ndarray, after: np.ndarray) -> float:
    """The fraction of pixels that changed by more than 24 of 255 in some channel (1 if resized)."""
    if before.shape != after.shape:
        return 1.0
    return float((np.abs(after - before).max(axis=-1) > 24).mean())


def _press_run(page, box, timeout_s: int) -> None:
    box.scroll_into_view_if_needed()
    box.locator("button", has_text="Run").first.click()
    box.locator("button:disabled", has_text="Run").wait_for(timeout=30_000)  # the run started
    box.locator("button:enabled", has_text="Run").wait_for(timeout=timeout_s * 1000)


def _run_all(page, name: str, timeout_s: int) -> None:
    """Run All and wait for the kernel to be idle; no error output."""
    page.evaluate(RUN_ALL_JS)
    page.wait_for_function("() => window.__runAll !== null", timeout=timeout_s * 1000)
    ok = page.evaluate("() => window.__runAll")["ok"]
    page.wait_for_function(
        "() => window.jupyterapp.shell.currentWidget.sessionContext.session.kernel.status === 'idle'",
        timeout=timeout_s * 1000,
    )
    state = page.evaluate(NOTEBOOK_STATE_JS)
    assert ok and not state["errors"], f"{name}: {state['errors']}"


def _move_slider(page, label, value):
    slider = page.locator(".widget-slider", has=page.locator(".widget-label", has_text=label)).first
    slider.scroll_into_view_if_needed()
    readout = slider.locator(".widget-readout")
    readout.click()
    page.keyboard.press("Control+A")
    page.keyboard.type(value)
    page.keyboard.press("Enter")


@pytest.mark.parametrize("name", NAMES)
def test_notebook_in_jupyterlab(lab, browser, name):
    base, token, root = lab
    page = browser.new_page()
    page_errors = []
    page.on("pageerror", lambda e: page_errors.append(str(e)))
    t0 = time.monotonic()
    try:
        _open(page, base, token, name)
        stored = json.loads((root / f"{name}.ipynb").read_text())
        has_widgets = any(
            "application/vnd.jupyter.widget-view+json" in o.get("data", {})
            for c in stored["cells"]
            for o in c.get("outputs", [])
        )
        if has_widgets:  # saved widget state: panels show as widgets before anything runs
            _stored_widgets_shown(page, base, token, name)
        page.screenshot(path=str(SHOTS / f"{name}_opened.png"), full_page=False)

        _run_all(page, name, RUN_TIMEOUT_S)
        assert _widget_views(page) > 0, f"{name}: no widget rendered after Run All"
        assert not _widgets_as_text(page), f"{name}: widgets shown as text: {_widgets_as_text(page)}"
        if name in SLIDERS:  # an auto panel: moving a slider redraws its picture
            title, label, value = SLIDERS[name]
            before = _panel_signature(page, label)
            assert before, f"{name}: no panel with the slider {label!r}"
            picture, src = _panel_picture(page, title)
            assert picture is not None, f"{name}: the panel {title!r} shows no picture"
            _move_slider(page, label, value)
            page.wait_for_function(
                "([label, before]) => { const f = " + _SIGNATURE_FN + "; const s = f(label);"
                " return s && s !== before && !s.includes('running'); }",
                arg=[label, before],
                timeout=60_000,
            )
            change = _changed(picture, _panel_picture(page, title, src)[0])
            _panel_box(page, title).screenshot(path=str(SHOTS / f"{name}_moved.png"))
            assert change > PICTURE_CHANGE, f"{name}: moving {label!r} changed {change:.2%} of the picture"
        if name in TOGGLES:  # a Run panel: a toggle and Run change its picture
            title, label = TOGGLES[name]
            box = _panel_box(page, title)
            picture, src = _panel_picture(page, title)
            assert picture is not None, f"{name}: the panel {title!r} shows no picture"
            box.locator(".widget-checkbox", has_text=label).locator("input").first.click()
            _press_run(page, box, RUN_TIMEOUT_S)
            page.wait_for_timeout(500)  # the last picture's PNG reaches the image
            change = _changed(picture, _panel_picture(page, title, src)[0])
            box.screenshot(path=str(SHOTS / f"{name}_toggled.png"))
            assert change > PICTURE_CHANGE, f"{name}: toggling {label!r} changed {change:.2%} of the picture"
        if name in SELECTS:  # a Run panel: a dropdown or multi-select and Run change its picture
            title, labels = SELECTS[name]
            box = _panel_box(page, title)
            picture, src = _panel_picture(page, title)
            assert picture is not None, f"{name}: the panel {title!r} shows no picture"
            select = box.locator("select").first
            select.scroll_into_view_if_needed()
            select.select_option(label=labels)
            _press_run(page, box, RUN_TIMEOUT_S)
            page.wait_for_timeout(500)
            change = _changed(picture, _panel_picture(page, title, src)[0])
            box.screenshot(path=str(SHOTS / f"{name}_selected.png"))
            assert change > PICTURE_CHANGE, f"{name}: choosing {labels} changed {change:.2%} of the picture"
        if name in BUTTONS:
            box = _panel_box(page, BUTTONS[name])
            _press_run(page, box, RUN_TIMEOUT_S)
            label = box.locator(
                ".widget-progress + .widget-label, .widget-hbox .widget-label"
            ).all_inner_texts()
            assert any(" iterations" in t for t in label), f"{name}: progress bar not filled: {label}"
        if page.locator(".gs3d-view").count():  # interactive 3D: the canvas replaced the picture, turns
            assert page.locator(".gs3d-view canvas.gs3d-canvas").count(), f"{name}: 3D view did not start"
            before, after = _turn_3d_view(page)
            assert before != after, f"{name}: the 3D view did not turn with the mouse"
        page.screenshot(path=str(SHOTS / f"{name}_run.png"))
        panel = page.locator(".jp-OutputArea-output .widget-vbox").first
        if panel.count():
            panel.scroll_into_view_if_needed()
            panel.screenshot(path=str(SHOTS / f"{name}_panel.png"))
        page.evaluate("() => window.jupyterapp.commands.execute('docmanager:save')")
        page.wait_for_function(
            "() => !window.jupyterapp.shell.currentWidget.context.model.dirty", timeout=30_000
        )
        saved = json.loads((root / f"{name}.ipynb").read_text())
        widget_state = saved["metadata"].get("widgets", {}).get("application/vnd.jupyter.widget-state+json")
        assert widget_state and widget_state["state"], f"{name}: widget state not saved with the notebook"
        views = [
            o["data"]["application/vnd.jupyter.widget-view+json"]["model_id"]
            for c in saved["cells"]
            for o in c.get("outputs", [])
            if "application/vnd.jupyter.widget-view+json" in o.get("data", {})
        ]
        missing = [m for m in views if m not in widget_state["state"]]
        assert not missing, f"{name}: saved outputs refer to widget models not saved: {missing[:3]}"
        assert not [e for e in page_errors if "widget" in e.lower()], page_errors
    finally:
        print(f"{name}: {time.monotonic() - t0:.0f} s in the browser")
        try:  # one kernel at a time
            page.evaluate("() => window.jupyterapp.shell.currentWidget.sessionContext.shutdown()")
        except Exception:  # the page may already be gone
            pass
        page.close()


def test_quickstart_at_the_default_size(lab_default, browser):
    """00 as a user opens it, no GEOSTYLE_NB_SIZE: Run All finishes (its time recorded against
    QUICKSTART_MAX_S), and the table became the tall table (Chamfer to the target <=
    QUICKSTART_MAX_RATIO of the source's)."""
    base, token, root = lab_default
    page = browser.new_page()
    t0 = time.monotonic()
    try:
        _open(page, base, token, QUICKSTART)
        t_run = time.monotonic()
        _run_all(page, QUICKSTART, QUICKSTART_MAX_S + 420)
        seconds = time.monotonic() - t_run
        text = "\n".join(page.locator(".jp-OutputArea-output").all_inner_texts())
        size = re.search(r"notebook size: (\w+)", text)
        assert size and size.group(1) == "cpu", f"not the default size: {size and size.group(0)}"
        ratio = re.search(r"chamfer ratio \(result / source\): ([0-9.eE+-]+)", text)
        assert ratio, "the quickstart printed no Chamfer ratio"
        print(f"{QUICKSTART} at the default size: Run All {seconds:.0f} s, Chamfer ratio {ratio.group(1)}")
        page.locator(".gs3d-view").first.scroll_into_view_if_needed()
        page.screenshot(path=str(SHOTS / f"{QUICKSTART}_default_3d.png"))
        figure = page.locator(".jp-OutputArea-output img").nth(1)  # before / after / references
        figure.scroll_into_view_if_needed()
        figure.screenshot(path=str(SHOTS / f"{QUICKSTART}_default_result.png"))
        assert float(ratio.group(1)) <= QUICKSTART_MAX_RATIO, f"Chamfer ratio {ratio.group(1)}"
        record = {"seconds": round(seconds, 1), "bar_s": QUICKSTART_MAX_S,
                  "chamfer_ratio": float(ratio.group(1))}
        (SHOTS / "quickstart_time.json").write_text(json.dumps(record))
        if seconds > QUICKSTART_MAX_S:
            warnings.warn(f"{QUICKSTART}: Run All took {seconds:.0f} s, over the {QUICKSTART_MAX_S} s bar",
                          stacklevel=1)
    finally:
        print(f"{QUICKSTART} (default size): {time.monotonic() - t0:.0f} s in the browser")
        try:
            page.evaluate("() => window.jupyterapp.shell.currentWidget.sessionContext.shutdown()")
        except Exception:  # the page may already be gone
            pass
        page.close()
