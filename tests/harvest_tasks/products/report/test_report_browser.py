"""The HTML report of a real run, opened in a real browser (Debian's Chromium, driven by
Playwright): it loads without errors, every picture decodes, the 3D view draws and turns when
dragged, and the first screen has the summary, the persons and the identity timeline, with the
per-joint tables folded below. A 3-person synthetic keypoint session, harvested without the 2D
model; the last person enters late, so the timeline has a gap."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import skip_or_fail
from harvest_tasks.products.report import build_report
from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import HarvestContext, run_all_stages
from harvest_tasks.synthetic.multiperson import make_multiperson_session
from storage_schemas.configs import FusionConfig, PipelineConfig

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

CHROMIUM = Path("/usr/bin/chromium")
# No network, no first-run or background work: the report must stand on its own, and the browser
# must not try to reach anything from a machine that cannot.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
NUM_FRAMES, NUM_PEOPLE = 16, 3
VIEWPORT = {"width": 1280, "height": 900}

# The viewer's canvas as a summary, kept in the page between calls: how many pixels differ from
# its first pixel (the background), how many distinct colours it has, and (once a snapshot is
# taken) how many pixels differ from the snapshot.
CANVAS_PIXELS_JS = """
(snapshot) => {
  const canvas = document.getElementById("viewer");
  const pixels = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
  let unlikeBackground = 0, changed = 0;
  const colours = new Set();
  for (let i = 0; i < pixels.length; i += 4) {
    const rgb = (pixels[i] << 16) | (pixels[i + 1] << 8) | pixels[i + 2];
    colours.add(rgb);
    if (pixels[i] !== pixels[0] || pixels[i + 1] !== pixels[1] || pixels[i + 2] !== pixels[2]) unlikeBackground++;
    if (window.harvestSnapshot && rgb !== window.harvestSnapshot[i / 4]) changed++;
  }
  if (snapshot) {
    window.harvestSnapshot = new Int32Array(pixels.length / 4);
    for (let i = 0; i < pixels.length; i += 4) {
      window.harvestSnapshot[i / 4] = (pixels[i] << 16) | (pixels[i + 1] << 8) | pixels[i + 2];
    }
  }
  return {unlikeBackground: unlikeBackground, colours: colours.size, changed: changed, total: pixels.length / 4};
}
"""


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """The report of a harvested 3-person keypoint session."""
    tmp = tmp_path_factory.mktemp("report-browser")
    written = make_multiperson_session(tmp / "people", num_frames=NUM_FRAMES, num_people=NUM_PEOPLE, form="keypoints")
    session = load_session(written.path)
    store = str(tmp / "store")
    results = run_all_stages(HarvestContext(session, store, PipelineConfig(fusion=FusionConfig(grid_size=32))))
    return build_report(store, session, stage_results=results)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    """A fresh headless Chromium profile; closed (and its processes with it) after the module."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        skip_or_fail(f"Playwright is not installed: {exc}")
    if not CHROMIUM.is_file():
        skip_or_fail(f"no browser at {CHROMIUM} (apt-get install chromium)")
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(profile), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS, viewport=VIEWPORT)
        try:
            yield context
        finally:
            context.close()


@pytest.fixture(scope="module")
def opened(browser, report):
    """The report opened from its file:// URL, with what went wrong while it loaded: console
    errors, uncaught page errors and any request that left the file (the report embeds all)."""
    page = browser.new_page()
    problems = {"console": [], "page": [], "requests": []}

    def on_console(message):
        if message.type == "error":
            problems["console"].append(message.text)

    def on_request(request):
        if not request.url.startswith(("file:", "data:")):
            problems["requests"].append(request.url)

    page.on("console", on_console)
    page.on("pageerror", lambda error: problems["page"].append(str(error)))
    page.on("request", on_request)
    page.goto(Path(report.html).resolve().as_uri(), wait_until="load")
    return page, problems


@pytest.mark.slow
def test_report_loads_without_errors(opened):
    page, problems = opened
    assert problems["page"] == [], f"uncaught errors in the page: {problems['page']}"
    assert problems["console"] == [], f"console errors: {problems['console']}"
    assert problems["requests"] == [], f"the report fetched: {problems['requests']}"
    assert page.title().startswith("Harvest report:")


def test_every_picture_decodes(opened, report):
    page, _ = opened
    images = page.evaluate("Array.from(document.images, i => ({alt: i.alt, complete: i.complete, width: i.naturalWidth}))")
    assert len(images) == len(report.pictures)
    undecoded = [image["alt"] for image in images if not (image["complete"] and image["width"] > 0)]
    assert undecoded == [], f"pictures that do not decode: {undecoded}"


@pytest.mark.slow
def test_viewer_draws_and_turns_when_dragged(opened):
    page, _ = opened
    viewer = page.locator("#viewer")
    viewer.scroll_into_view_if_needed()
    before = page.evaluate(CANVAS_PIXELS_JS, True)
    # The floor grid, the axes and three skeletons: far more than a blank canvas's one colour.
    assert before["unlikeBackground"] > 0.01 * before["total"], before
    assert before["colours"] > 20, before
    assert "frame" in page.locator("#frame-label").inner_text()
    box = viewer.bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 150, y + 40, steps=10)
    page.mouse.up()
    after = page.evaluate(CANVAS_PIXELS_JS, False)
    assert after["changed"] > 0.005 * after["total"], f"dragging the view changed {after['changed']} pixels"
    assert after["unlikeBackground"] > 0.01 * after["total"], after


def test_first_screen_says_how_the_harvest_went(opened):
    page, _ = opened
    persons_rows = page.locator("#persons table tbody tr")
    assert persons_rows.count() == NUM_PEOPLE
    assert persons_rows.first.is_visible()
    timeline = page.locator("#identity-timeline img")
    assert timeline.is_visible()
    assert timeline.evaluate("image => image.naturalWidth") > 0
    # The summary, the persons and the timeline open the page; the pictures of a frame and the 3D
    # view come before the plots over time and the per-joint and per-limb tables, which stay
    # folded until opened.
    page.evaluate("window.scrollTo(0, 0)")
    top = {name: page.locator(selector).bounding_box()["y"] for name, selector in (
        ("summary", "#summary"), ("persons", "#persons"), ("timeline", "#identity-timeline"),
        ("pictures", "#pictures"), ("viewer", "#viewer"), ("over time", "#over-time"), ("details", "#details"))}
    assert top["summary"] < top["persons"] < top["timeline"] < VIEWPORT["height"], top
    assert top["timeline"] < top["viewer"] < top["over time"] < top["details"], top
    joints = page.locator("#details details").first
    assert not joints.locator("table").is_visible()
    joints.locator("summary").click()
    assert joints.locator("table").is_visible()
    assert joints.locator("table tbody tr").count() > 0
    joints.locator("summary").click()  # folded again: the page as it loaded, for the screenshot


def test_screenshot(opened, tmp_path):
    page, _ = opened
    page.evaluate("window.scrollTo(0, 0)")
    path = tmp_path / "report.png"
    page.screenshot(path=str(path), full_page=True)
    assert path.stat().st_size > 0
    print(f"screenshot of the report: {path}")
