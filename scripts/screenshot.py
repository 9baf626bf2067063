"""Screenshot a local page in headless Chromium (Debian /usr/bin/chromium) with a software GL.

Usage: python scripts/screenshot.py URL OUT.png [WAIT_S]
Used for the README screenshots of the Rerun web viewer (`rerun --serve-web FILE.rrd`).
"""

import sys
import time

from playwright.sync_api import sync_playwright

url, out = sys.argv[1], sys.argv[2]
with sync_playwright() as p:
    b = p.chromium.launch(
        executable_path="/usr/bin/chromium",
        args=[
            "--headless=new",
            "--no-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--ignore-gpu-blocklist",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
        ],
    )
    pg = b.new_page(viewport={"width": 1400, "height": 850})
    msgs = []
    pg.on("console", lambda m: msgs.append(m.text))
    pg.goto(url)
    time.sleep(float(sys.argv[3]) if len(sys.argv) > 3 else 20)
    pg.screenshot(path=out)
    print("\n".join(msgs[-10:]))
    b.close()
