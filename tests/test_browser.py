"""The demo report in a real browser: every image decodes, no error, every section present.

Needs Debian's chromium (``.ci/run`` installs it). Outside CI the test is skipped when no
browser is installed; in CI (``CI=true``) a missing browser is a failure.
"""

import html
import json
import os
import re
import shutil
import subprocess

import pytest

from erakit.cli import main
from erakit.report import CONTROL_SECTIONS, SECTIONS

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--virtual-time-budget=10000"]


def browser():
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed; .ci/run installs Debian's chromium")
        pytest.skip("no chromium on this machine")
    return exe


def test_demo_report_renders(tmp_path, capsys):
    exe = browser()
    assert main(["demo", "--out", str(tmp_path / "d")]) == 0
    capsys.readouterr()
    page = tmp_path / "d" / "report.html"
    profile = tmp_path / "profile"
    dom = subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", "--dump-dom", page.as_uri()],
                         capture_output=True, text=True, timeout=180).stdout
    m = re.search(r'data-check="([^"]*)"', dom)
    assert m, "the page's self-check did not run (JavaScript error or no load event)"
    check = json.loads(html.unescape(m.group(1)))
    assert check["errors"] == [] and check["broken"] == 0 and check["images"] >= 15, check  # 9 paper figures and the report's own
    for sid in (*SECTIONS, "paper", *CONTROL_SECTIONS):
        assert sid in check["sections"], sid
    shot = tmp_path / "report.png"
    subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", "--window-size=1280,4000",
                    f"--screenshot={shot}", page.as_uri()], capture_output=True, timeout=180)
    assert shot.exists() and shot.stat().st_size > 50_000  # a blank page is a few kB
