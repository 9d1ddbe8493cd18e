"""Headless Chromium for the HTML report tests: render a page and report which <img> failed to
load (naturalWidth 0), with a JS check injected into a copy of the page beside it."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
SKIP_REASON = "chromium is not installed (`make setup` installs it: apt-get install chromium)"
IMG_CHECK = """<script>window.addEventListener('load', function () {
  var imgs = Array.from(document.images);
  var bad = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); }).map(function (i) { return i.getAttribute('src'); });
  var d = document.createElement('div'); d.id = 'imgcheck';
  d.textContent = 'images=' + imgs.length + ' broken=' + bad.length + ' ' + bad.join(' ');
  document.body.appendChild(d);
});</script>"""


def image_check(page: Path, profile: Path) -> tuple[int, list[str]]:
    """(number of <img> on the page, src of those that did not load)."""
    check = page.with_name("imgcheck-" + page.name)
    check.write_text(page.read_text().replace("</body>", IMG_CHECK + "</body>"))
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={profile}",
        "--virtual-time-budget=10000",
        "--dump-dom",
        check.as_uri(),
    ]
    try:
        dom = subprocess.run(cmd, capture_output=True, text=True, timeout=120).stdout
    finally:
        check.unlink(missing_ok=True)
    found = re.search(r'<div id="imgcheck">images=(\d+) broken=(\d+) ?([^<]*)</div>', dom)
    assert found, f"no check result in Chromium's DOM:\n{dom[-2000:]}"
    return int(found.group(1)), found.group(3).split()
