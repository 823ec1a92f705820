#!/usr/bin/env python3
"""Real-browser check of the FibVLA-serve live dashboard (GET /).

Loads the page in Debian's headless Chromium through Playwright for Python,
waits for the latency chart to draw data (and, with --expect-session, for a
session row), clicks the first session row, waits for its hindsight image,
checks that the page logged no console errors and made no failed same-origin
requests, saves a full-page screenshot and prints one JSON line with what it
found. Exits 0 when every check passed, 1 on a failed check, 2 when the test
itself could not run (Playwright or Chromium missing, bad arguments).

    python3 tests/browser/dashboard_test.py --url http://127.0.0.1:PORT/ \
        --session-wait 30 --screenshot OUT.png [--expect-session]

Setup (never `playwright install`; it downloads a browser and cannot here):
    apt-get install -y chromium
    pip install -r tests/browser/requirements.txt
"""
import argparse
import json
import os
import sys
import time
from urllib.parse import urlparse

CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
CHARTS = ["latency", "rate", "cache", "batch"]


class CheckFailed(Exception):
    pass


def origin(url):
    u = urlparse(url)
    port = u.port or {"http": 80, "https": 443}.get(u.scheme)
    return (u.scheme, (u.hostname or "").lower(), port)


def parse_viewport(s):
    try:
        w, h = s.lower().split("x")
        return {"width": int(w), "height": int(h)}
    except ValueError:
        raise argparse.ArgumentTypeError("viewport must look like 1366x768")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", required=True, help="dashboard URL, e.g. http://127.0.0.1:8080/")
    ap.add_argument("--session-wait", type=float, default=30.0,
                    help="seconds to wait for chart data and a session row (default 30)")
    ap.add_argument("--screenshot", required=True, help="where to save the full-page PNG screenshot")
    ap.add_argument("--expect-session", action="store_true",
                    help="fail unless a session row appears and its hindsight image loads")
    ap.add_argument("--viewport", type=parse_viewport, default=parse_viewport("1366x768"),
                    help="browser viewport WIDTHxHEIGHT (default 1366x768)")
    ap.add_argument("--settle", type=float, default=2.0,
                    help="seconds to keep watching for errors after the checks (default 2)")
    ap.add_argument("--chromium", default=os.environ.get("CHROMIUM", "/usr/bin/chromium"),
                    help="Chromium executable (default /usr/bin/chromium or $CHROMIUM)")
    args = ap.parse_args(argv)

    report = {"ok": False, "url": args.url, "screenshot": None}
    t_start = time.monotonic()

    def emit(code, error=None):
        report["elapsed_s"] = round(time.monotonic() - t_start, 2)
        if error:
            report["error"] = error
        print(json.dumps(report, sort_keys=False), flush=True)
        if error:
            print("dashboard_test: FAIL: " + error, file=sys.stderr, flush=True)
        return code

    try:
        from playwright.sync_api import sync_playwright, TimeoutError as PwTimeout
    except ImportError as e:
        return emit(2, "Playwright for Python is not installed (%s): pip install -r tests/browser/requirements.txt" % e)
    if not os.path.exists(args.chromium):
        return emit(2, "no Chromium at %s: apt-get install -y chromium" % args.chromium)

    page_origin = origin(args.url)
    console_errors, page_errors, failed = [], [], []
    collecting = {"on": True}

    def same_origin(u):
        try:
            return origin(u) == page_origin
        except ValueError:
            return False

    def on_console(msg):
        if collecting["on"] and msg.type == "error":
            loc = msg.location or {}
            console_errors.append({"text": msg.text[:500], "url": loc.get("url", "")})

    def on_pageerror(err):
        if collecting["on"]:
            page_errors.append(str(err)[:500])

    def on_requestfailed(req):
        if collecting["on"] and same_origin(req.url):
            failed.append({"url": req.url, "failure": req.failure or "failed"})

    def on_response(resp):
        if collecting["on"] and same_origin(resp.url) and resp.status >= 400:
            failed.append({"url": resp.url, "status": resp.status})

    with sync_playwright() as pw:
        try:
            browser = pw.chromium.launch(executable_path=args.chromium, args=CHROMIUM_ARGS)
        except Exception as e:  # noqa: BLE001 - report why the browser did not start
            return emit(2, "could not start Chromium at %s: %s" % (args.chromium, str(e).splitlines()[0]))
        report["browser"] = browser.version
        page = None
        code, error = 0, None
        try:
            ctx = browser.new_context(viewport=args.viewport, device_scale_factor=1)
            page = ctx.new_page()
            page.on("console", on_console)
            page.on("pageerror", on_pageerror)
            page.on("requestfailed", on_requestfailed)
            page.on("response", on_response)

            deadline = time.monotonic() + args.session_wait

            def remaining_ms(minimum=1.0):
                return max(minimum, deadline - time.monotonic()) * 1000

            try:
                resp = page.goto(args.url, wait_until="load", timeout=max(args.session_wait, 10) * 1000)
            except Exception as e:  # noqa: BLE001
                raise CheckFailed("could not load %s: %s" % (args.url, str(e).splitlines()[0]))
            if resp is None or resp.status != 200:
                raise CheckFailed("GET %s answered %s" % (args.url, resp.status if resp else "nothing"))
            if page.locator('[data-testid="status"]').count() != 1:
                raise CheckFailed('the page has no [data-testid="status"] strip: is this the dashboard?')

            # 1. the latency chart draws at least two points
            try:
                page.wait_for_function(
                    """() => { const c = document.querySelector('[data-testid="chart-latency"]');
                               return c && Number(c.getAttribute('data-points') || 0) >= 2; }""",
                    timeout=remaining_ms())
            except PwTimeout:
                raise CheckFailed(
                    "the latency chart did not report data-points >= 2 within %gs (data-points=%s, status: %s)"
                    % (args.session_wait, page.get_attribute('[data-testid="chart-latency"]', "data-points"),
                       status_text(page)))

            # 2. a session row
            rows = page.locator('[data-testid="session-row"]')
            if args.expect_session:
                try:
                    rows.first.wait_for(state="visible", timeout=remaining_ms())
                except PwTimeout:
                    raise CheckFailed("no session row appeared within %gs (table: %s)"
                                      % (args.session_wait, page.inner_text('[data-testid="sessions"]')[:200].replace("\n", " | ")))
            report["session_rows"] = rows.count()

            # 3. click the first row; its hindsight image loads
            if report["session_rows"] > 0:
                first = rows.first
                sid = first.get_attribute("data-session-id")
                first.click()
                report["selected_session"] = sid
                hs_ms = max(remaining_ms(), 10000)
                try:
                    page.wait_for_function(
                        """(sid) => { const r = document.querySelector('[data-testid="session-row"][data-session-id="' + CSS.escape(sid) + '"]');
                                      const img = document.querySelector('img[data-testid="hindsight"]');
                                      return (!r || r.getAttribute('aria-selected') === 'true') && img && img.complete && img.naturalWidth > 0; }""",
                        arg=sid, timeout=hs_ms)
                except PwTimeout:
                    raise CheckFailed("the hindsight image of session %s did not load within %.0fs (detail: %s)"
                                      % (sid, hs_ms / 1000, " ".join(page.inner_text("#detail").split())[:200]))
                report["hindsight"] = page.evaluate(
                    """() => Array.from(document.querySelectorAll('img[data-testid="hindsight"]')).map(i => ({
                           camera: i.getAttribute('data-camera'), natural_width: i.naturalWidth,
                           natural_height: i.naturalHeight, shown_width: i.width, shown_height: i.height }))""")
            else:
                report["hindsight"] = None

            # 4. keep polling for a moment: later polls must not break either
            page.wait_for_timeout(int(args.settle * 1000))
            report.update(page_facts(page))
            if report["state"] not in ("ok", "warming"):
                raise CheckFailed("the status strip says %r (%s), not ready or warming up"
                                  % (report["state"], report["status"]))
        except CheckFailed as e:
            code, error = 1, str(e)
        except Exception as e:  # noqa: BLE001 - anything unexpected is a failed run, with the reason
            code, error = 1, "unexpected %s: %s" % (type(e).__name__, str(e).splitlines()[0] if str(e) else "")
        finally:
            collecting["on"] = False

        if page is not None:
            if "charts" not in report:
                try:
                    report.update(page_facts(page))
                except Exception:  # noqa: BLE001
                    pass
            try:
                os.makedirs(os.path.dirname(os.path.abspath(args.screenshot)), exist_ok=True)
                page.screenshot(path=args.screenshot, full_page=True)
                report["screenshot"] = args.screenshot
            except Exception as e:  # noqa: BLE001
                if code == 0:
                    code, error = 1, "could not save the screenshot: %s" % e
        browser.close()

    report["console_errors"] = console_errors
    report["page_errors"] = page_errors
    report["failed_requests"] = failed
    if code == 0:
        problems = []
        if console_errors:
            problems.append("%d console error(s), first: %s" % (len(console_errors), console_errors[0]["text"]))
        if page_errors:
            problems.append("%d uncaught page error(s), first: %s" % (len(page_errors), page_errors[0]))
        if failed:
            f = failed[0]
            problems.append("%d failed same-origin request(s), first: %s %s"
                            % (len(failed), f["url"], f.get("status", f.get("failure"))))
        if problems:
            code, error = 1, "; ".join(problems)
    elif failed and error:
        f = failed[0]
        error += " (also %d failed same-origin request(s), first: %s %s)" % (
            len(failed), f["url"], f.get("status", f.get("failure")))
    report["ok"] = code == 0
    return emit(code, error)


def status_text(page):
    try:
        return " ".join(page.inner_text('[data-testid="status"]').split())[:240]
    except Exception:  # noqa: BLE001
        return "?"


def page_facts(page):
    facts = page.evaluate(
        """(names) => {
             const charts = {};
             for (const n of names) {
               const c = document.querySelector('[data-testid="chart-' + n + '"]');
               charts[n] = c && c.hasAttribute('data-points') ? Number(c.getAttribute('data-points')) : (c ? 0 : null);
             }
             const st = document.querySelector('[data-testid="status"]');
             return { state: st ? st.getAttribute('data-state') : null, charts: charts,
                      session_rows: document.querySelectorAll('[data-testid="session-row"]').length,
                      title: document.title,
                      page_width: document.documentElement.scrollWidth,
                      page_height: document.documentElement.scrollHeight };
           }""", CHARTS)
    facts["status"] = status_text(page)
    return facts


if __name__ == "__main__":
    sys.exit(main())
