"""Regenerate docs/img/view.png: the browser test's page, saved by the test run itself.

Runs ``tests/test_view_browser.py::test_demo_and_a_second_group_member`` (the demo in channel 0
and a second member of the group through a relay, in headless Chromium) with
``RINIONS_VIEW_SCREENSHOT`` set, so the picture is what the test saw, not drawn by hand.

    python tools/screenshot_view.py [OUT.png]
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else ROOT / "docs" / "img" / "view.png").resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "RINIONS_VIEW_SCREENSHOT": str(out)}
    test = "tests/test_view_browser.py::test_demo_and_a_second_group_member"
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", test],
                            cwd=ROOT, env=env)
    if result.returncode == 0:
        print(f"wrote {out}")
    return result.returncode


if __name__ == "__main__":
    raise SystemExit(main())
