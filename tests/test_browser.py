"""The HTML reports as a reader's browser shows them (Playwright with a headless Chromium).

Each report is generated at a tiny size through its command — ``birl demo``, a small sweep
and ``birl report``, ``birl carfollowing fit`` and ``birl highway fit`` (the last two marked
slow) — and its ``index.html`` opened headless: every image loads (``naturalWidth > 0``) and
has a caption as its ``alt`` text, the page logs no console error, raises no page error and
requests nothing that fails, every relative link points to a file of the report, the
convergence banner is there where chains ran, and the tables have rows.

The browser is the system's Chromium (Debian: ``apt-get install chromium-headless-shell``;
Playwright's own browser download is not needed). ``BIRL_CHROMIUM`` names another
executable. Without Playwright or a browser the tests skip and say which is missing.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from matplotlib.figure import Figure

sync_api = pytest.importorskip(
    "playwright.sync_api", reason="playwright is not installed (pip install -e '.[dev]')"
)

ROOT = Path(__file__).resolve().parent.parent

#: Where a system Chromium is found, in order (after ``$BIRL_CHROMIUM``).
CHROMIUM_PATHS = (
    "/usr/lib/chromium/chromium-headless-shell",  # Debian's chromium-headless-shell
    "/usr/lib/chromium/chromium",
)
CHROMIUM_NAMES = ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome")


def chromium_executable() -> tuple[str | None, str]:
    """The browser to drive and, when there is none, why."""
    named = os.environ.get("BIRL_CHROMIUM")
    if named:
        if os.path.isfile(named) and os.access(named, os.X_OK):
            return named, ""
        return None, f"BIRL_CHROMIUM={named!r} is not an executable file"
    for path in CHROMIUM_PATHS:
        if os.path.isfile(path) and os.access(path, os.X_OK):
            return path, ""
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found, ""
    return None, (
        "no Chromium found (apt-get install chromium-headless-shell, or set BIRL_CHROMIUM to "
        "a Chromium executable)"
    )


@pytest.fixture(scope="module")
def browser():
    executable, why = chromium_executable()
    if executable is None:
        pytest.skip(why)
    with sync_api.sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=executable, args=["--no-sandbox"])
        yield chromium
        chromium.close()


def _cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    done = subprocess.run(
        [sys.executable, "-m", "birl", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env=env,
    )
    assert done.returncode == 0, f"birl {' '.join(args)} failed:\n{done.stderr[-3000:]}"
    return done


def open_report(browser, index: Path) -> dict:
    """Load a page and return what a reader would meet: problems, images, tables, banner."""
    assert index.is_file(), f"no HTML report at {index}"
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    problems: list[str] = []
    page.on(
        "console",
        lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None,
    )
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
    page.goto(index.as_uri(), wait_until="load")
    page.wait_for_function("Array.from(document.images).every(i => i.complete)")
    found = page.evaluate(
        """() => ({
        images: Array.from(document.images).map(i => ({
            src: i.getAttribute("src"), alt: i.alt, width: i.naturalWidth,
            shown: i.getBoundingClientRect().width})),
        tables: Array.from(document.querySelectorAll("table")).map(t => ({
            rows: t.querySelectorAll("tbody tr").length,
            headers: Array.from(t.querySelectorAll("thead th")).map(h => h.textContent.trim())})),
        banner: (() => { const b = document.getElementById("convergence");
            return b ? {cls: b.className, text: b.textContent} : null; })(),
        links: Array.from(document.querySelectorAll("a[href]")).map(a => a.getAttribute("href")),
        files: Array.from(document.querySelectorAll("ul.files a")).length,
        overflow: document.documentElement.scrollWidth - window.innerWidth,
        column: document.querySelector("main").getBoundingClientRect().width,
        })"""
    )
    page.close()
    found["problems"] = problems
    found["folder"] = index.parent
    return found


def check_report(found: dict, *, banner: bool, min_tables: int = 1, min_images: int = 1):
    """Assert what every report must satisfy; returns the findings for more checks."""
    assert found["problems"] == [], found["problems"]
    images = found["images"]
    assert len(images) >= min_images, f"expected at least {min_images} images; got {images}"
    unloaded = [i["src"] for i in images if i["width"] <= 0]
    assert unloaded == [], f"images that did not load: {unloaded}"
    no_alt = [i["src"] for i in images if not i["alt"] or i["alt"].endswith(".png")]
    assert no_alt == [], f"images without a caption as alt text: {no_alt}"
    assert found["overflow"] <= 0, "the page is wider than the window"
    wide = [i["src"] for i in images if i["shown"] > found["column"] + 0.5]
    assert wide == [], f"images wider than the page column: {wide}"
    tables = found["tables"]
    assert len(tables) >= min_tables, f"expected at least {min_tables} tables; got {len(tables)}"
    assert all(t["rows"] > 0 for t in tables), "a table without rows"
    raw = [h for t in tables for h in t["headers"] if re.fullmatch(r"[a-z0-9]+(_[a-z0-9]+)+", h)]
    assert raw == [], f"raw column names in the headers: {raw}"
    for href in found["links"]:
        if href.startswith("#"):
            continue
        assert "://" not in href, f"a link leaves the report: {href}"
        assert (found["folder"] / href).exists(), f"a link to a missing file: {href}"
    if banner:
        assert found["banner"] is not None, "no convergence banner"
        assert found["banner"]["cls"] in ("banner ok", "banner bad")
        assert "R-hat" in found["banner"]["text"] and "bulk ESS" in found["banner"]["text"]
    return found


# --------------------------------------------------------------------------- the checker
def test_the_checker_catches_a_broken_page(browser, tmp_path):
    fig = Figure(figsize=(3, 2))
    fig.add_subplot().plot([0, 1], [1, 0])
    from birl.reports import FigureBlock, write_html_report

    page = Path(
        write_html_report(
            tmp_path,
            title="Checker",
            sections={"A": [FigureBlock(fig, caption="A line."), pd.DataFrame({"a": [1]})]},
            convergence={
                "converged": True,
                "rhat_max": 1.0,
                "ess_bulk_min": 900.0,
                "rhat_threshold": 1.05,
                "ess_threshold": 400.0,
            },
        )
    )
    check_report(open_report(browser, page), banner=True)
    (tmp_path / "figure-1.png").unlink()
    with pytest.raises(AssertionError, match="request failed|did not load"):
        check_report(open_report(browser, page), banner=True)
    page.write_text(page.read_text().replace("</body>", "<script>undefinedCall()</script></body>"))
    assert any("undefinedCall" in p for p in open_report(browser, page)["problems"])


# --------------------------------------------------------------------------- the reports
def test_demo_report(browser, tmp_path):
    out = tmp_path / "demo"
    _cli(
        "demo",
        "--out",
        str(out),
        "--samples",
        "40",
        "--warmup",
        "20",
        "--thinning",
        "1",
        "--max-samples",
        "40",
        "--no-highway",
        "--no-progress",
    )
    found = check_report(
        open_report(browser, out / "index.html"), banner=True, min_tables=3, min_images=3
    )
    assert found["banner"]["cls"] == "banner bad"  # 40 draws cannot converge
    assert found["files"] >= 2 and "posterior.nc" in found["links"]
    headers = {h for t in found["tables"] for h in t["headers"]}
    assert {"HDI 5%", "HDI 95%", "R-hat", "bulk ESS", "ILE (p = 1)"} <= headers


def test_table61_report(browser, tmp_path):
    from birl.experiments import run_experiment
    from birl.experiments.methods import BIRLConfig

    run = tmp_path / "run"
    tiny = BIRLConfig(num_warmup=20, num_samples=40, thinning=2)
    result = run_experiment(
        settings="1",
        trials=1,
        methods="birl-exact,zero",
        out=run,
        workers=0,
        progress=False,
        method_configs={"birl-exact": tiny},
    )
    assert result.ok
    _cli("report", str(run))
    found = check_report(
        open_report(browser, run / "report" / "index.html"), banner=True, min_tables=5, min_images=3
    )
    assert "0 of 1 BIRL trials" in found["banner"]["text"]
    assert "trials.csv" in found["links"] and "posterior-s1-birl-exact.csv" in found["links"]
    headers = {h for t in found["tables"] for h in t["headers"]}
    assert {"HDI 5%", "worst R-hat", "min bulk ESS"} <= headers


@pytest.mark.slow
def test_carfollowing_report(browser, tmp_path):
    out = tmp_path / "cf"
    _cli("carfollowing", "fit", "--sampler", "policywalk", "--samples", "200",
         "--max-samples", "200", "--warmup", "100", "--idm-starts", "1", "--no-progress",
         "--no-features", "--out", str(out))  # fmt: skip
    check_report(open_report(browser, out / "index.html"), banner=True)


@pytest.mark.slow
def test_highway_report(browser, tmp_path):
    out = tmp_path / "hw"
    _cli("highway", "fit", "--folds", "2", "--max-scenarios", "6", "--sampler", "policywalk",
         "--samples", "20", "--warmup", "10", "--no-progress", "--out", str(out))  # fmt: skip
    found = check_report(
        open_report(browser, out / "index.html"), banner=True, min_tables=4, min_images=4
    )
    assert found["banner"]["cls"] == "banner bad"  # 80 iterations per chain cannot converge
    assert {"metrics.csv", "summary.csv", "folds.csv"} <= set(found["links"])
    headers = {h for t in found["tables"] for h in t["headers"]}
    assert {"scenario", "method", "Wilcoxon p vs IDM"} <= headers
