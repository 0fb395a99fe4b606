"""The report: built into a temporary directory, complete, and rendered by a real browser."""

import re
import shutil

import pytest

from safecbf.report import CLAIMS, ReportError, build_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "build"
    return build_report(out)


def test_index_has_every_claim_with_value_and_verdict(report):
    text = report.read_text()
    for c in CLAIMS:
        row = re.search(rf"<tr id='{c}'>(.*?)</tr>", text, re.S)
        assert row, c
        assert re.search(r"class='measured'>[^<]*\d", row.group(1)), c  # a measured number
        assert re.search(r"class='verdict [a-z-]+'>(reproduced|partly|not reproduced)<",
                         row.group(1)), c
    assert "reconstructed" in text and "paper" in text


def test_links_and_images_are_present(report):
    text = report.read_text()
    build = report.parent
    for href in set(re.findall(r"href='([^'#]+)(?:#[^']*)?'", text)):
        assert (build / href).exists(), href
    for stem in re.findall(r"href='([^'#]+)\.html#([^']+)'", text):
        page = (build / f"{stem[0]}.html").read_text()
        assert f'id="{stem[1]}"' in page, stem
    assert text.count("data:image/png;base64,") >= 6
    assert (build / "mathjax" / "MathJax.js").exists()


def test_student_answers_are_hidden(report):
    page = (report.parent / "04_qp1_infeasibility.html").read_text()
    assert "sc.replace(rho=" not in page and "Exercise" in page


def test_failing_notebook_keeps_previous_report(report, tmp_path):
    import nbformat

    bad = tmp_path / "bad.ipynb"
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("x = 1"),
                                         nbformat.v4.new_code_cell("assert x == 2, 'x is 1'")])
    nbformat.write(nb, bad)
    out = report.parent
    before = report.read_text()
    with pytest.raises(ReportError, match=r"notebook bad.ipynb failed in cell 1: .*x is 1"):
        build_report(out, notebooks=[bad])
    assert report.read_text() == before
    assert not list(out.parent.glob("build.tmp-*"))


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed")
def test_report_renders_in_headless_chromium(report):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=CHROMIUM,
            args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"])
        page = browser.new_page()
        errors = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        failed = []
        page.on("requestfailed", lambda r: failed.append(r.url))
        for name in ("index.html", "05_qp2_safe_tracking.html"):
            page.goto((report.parent / name).as_uri())
            page.wait_for_function(
                "() => window.MathJax && MathJax.Hub && MathJax.Hub.queue.pending === 0 "
                "&& document.querySelectorAll('.MathJax_MathML math').length > 0",
                timeout=60_000)
            n_math = page.evaluate("document.querySelectorAll('.MathJax_MathML math').length")
            images = page.evaluate(
                "Array.from(document.images).map(i => [i.complete, i.naturalWidth])")
            assert n_math > 0, name
            assert images and all(ok and w > 0 for ok, w in images), (name, images)
            assert "Math Processing Error" not in page.content()
        browser.close()
    assert not errors, (errors, failed)
    assert not failed, failed  # nothing fetched from the network or missing
