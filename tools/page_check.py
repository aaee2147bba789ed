#!/usr/bin/env python3
"""The monitor page in a real browser: runs `expressd demo` with the monitor on, loads the page
in Debian's headless Chromium (driven over the DevTools protocol), and checks that

- the DOM holds one bar per shape, named as the daemon's VMC output names them (52),
- the bars and the front view of the markers move (two screenshots a second apart differ),
- a marker the input lacks is drawn (the page says how many are missing),
- moving the intensity slider (a mouse click on it, one value at a time) sets the daemon's
  intensity (read back from /api/status) and changes the weights it sends over OSC,
- the emotion buttons and calibrate act as OSC control does,
- off loopback the page is refused without the token and, opened with `?token=`, passes it on
  to its WebSocket,
- the page asks for nothing but the daemon's own address (a request log of every request
  and WebSocket the page makes), with name resolution cut off.

usage: page_check.py EXPRESSD_BINARY WORKDIR [--screenshot PNG]
Prints what it saw; exits 1 with the reason when a check fails.
"""
import base64
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import websocket  # websocket-client, from PyPI
from pythonosc.osc_packet import OscPacket


def fail(why):
    print(f"page_check: {why}", file=sys.stderr)
    sys.exit(1)


def free_port(kind):
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


class Osc(threading.Thread):
    """Every VMC frame the daemon sends: a dict of name -> value per Apply."""

    def __init__(self, port):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.2)
        self.frames, self.cur, self.lock, self.running = [], {}, threading.Lock(), True

    def run(self):
        while self.running:
            try:
                d, _ = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            for m in OscPacket(d).messages:
                a = m.message.address
                if a == "/VMC/Ext/Blend/Val":
                    self.cur[m.message.params[0]] = m.message.params[1]
                elif a == "/VMC/Ext/Blend/Apply":
                    with self.lock:
                        self.frames.append((time.time(), self.cur))
                    self.cur = {}

    def since(self, t0):
        with self.lock:
            return [f for t, f in self.frames if t >= t0]


class Cdp:
    """A DevTools protocol session on one page, which logs every request the page makes."""

    def __init__(self, url):
        self.ws = websocket.create_connection(url, timeout=10, suppress_origin=True)
        self.next, self.events = 0, []

    def call(self, method, **params):
        self.next += 1
        me = self.next
        self.ws.send(json.dumps({"id": me, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == me:
                if "error" in msg:
                    fail(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def js(self, expr):
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            fail(f"page script failed: {expr}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def requests(self):
        """Every URL the page asked for (HTTP and WebSocket)."""
        self.call("Runtime.evaluate", expression="1")  # flush pending events
        out = []
        for e in self.events:
            m, p = e.get("method"), e.get("params", {})
            if m == "Network.requestWillBeSent":
                out.append(p["request"]["url"])
            elif m == "Network.webSocketCreated":
                out.append(p["url"])
        return out

    def shot(self, rect):
        clip = {"x": rect["x"], "y": rect["y"], "width": rect["width"], "height": rect["height"], "scale": 1}
        return base64.b64decode(self.call("Page.captureScreenshot", format="png", clip=clip)["data"])


def wait_for(what, f, seconds=15):
    end = time.time() + seconds
    while time.time() < end:
        v = f()
        if v:
            return v
        time.sleep(0.1)
    fail(f"timed out waiting for {what}")


def log_has(log, s):
    """Whether a daemon's log file (open for writing) holds `s` yet."""
    log.flush()
    with open(log.name) as f:
        return s in f.read()


def status(mon):
    with urllib.request.urlopen(f"http://{mon}/api/status", timeout=5) as r:
        return json.load(r)


def smile(frames):
    v = [f["mouthSmileLeft"] for f in frames if "mouthSmileLeft" in f]
    return sum(v) / len(v) if v else float("nan")


def main():
    binary, work = sys.argv[1], sys.argv[2]
    shot_path = sys.argv[sys.argv.index("--screenshot") + 1] if "--screenshot" in sys.argv else None
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if not chromium:
        fail("no chromium on PATH (Debian's package chromium)")
    osc_port, mon_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    mon = f"127.0.0.1:{mon_port}"
    osc = Osc(osc_port)
    osc.start()
    log = open(os.path.join(work, "page_demo.log"), "w+")
    demo = subprocess.Popen([binary, "demo", "--seconds", "120", "--osc", f"127.0.0.1:{osc_port}", "--monitor", mon],
                            stderr=log, stdout=subprocess.DEVNULL)
    profile = os.path.join(work, "chromium-profile")
    browser = None
    try:
        said = lambda s: log_has(log, s)
        wait_for("the demo's monitor line", lambda: said(f"monitor on http://{mon}/"), 60)
        wait_for("OSC frames from the demo", lambda: len(osc.frames) > 30, 30)
        browser = subprocess.Popen([
            chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--disable-extensions", "--disable-default-apps", "--mute-audio",
            # The network cut off: no name resolves; only the daemon's own address is there.
            "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1",
            f"--user-data-dir={profile}", "--remote-debugging-port=0", "--window-size=1500,1100",
            "about:blank"], stdout=subprocess.DEVNULL, stderr=open(os.path.join(work, "chromium.log"), "w"))
        port_file = os.path.join(profile, "DevToolsActivePort")
        wait_for("chromium's DevTools port", lambda: os.path.exists(port_file) and open(port_file).read().count("\n") >= 1, 30)
        devtools = int(open(port_file).read().split("\n")[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{devtools}/json/list", timeout=5) as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        cdp = Cdp(page["webSocketDebuggerUrl"])
        cdp.call("Network.enable")
        cdp.call("Page.enable")
        cdp.call("Emulation.setDeviceMetricsOverride", width=1500, height=1100, deviceScaleFactor=1, mobile=False)
        cdp.call("Page.navigate", url=f"http://{mon}/")

        # One bar per shape, named as the VMC output names them.
        wait_for("52 bars", lambda: cdp.js("document.querySelectorAll('.bar').length") == 52)
        bars = cdp.js("[...document.querySelectorAll('.bar')].map(b => b.dataset.shape + '|' + b.querySelector('.name').textContent)")
        names = [b.split("|")[0] for b in bars]
        if any(a != b for a, b in (x.split("|") for x in bars)):
            fail("a bar's label is not its shape's name")
        vmc = set(osc.frames[-1][1].keys())
        if set(names) != vmc or len(names) != len(vmc):
            fail(f"the bars ({len(names)}) are not the shapes the daemon sends ({len(vmc)}): {sorted(set(names) ^ vmc)[:5]}")
        wait_for("the page to go live", lambda: cdp.js("document.getElementById('conn').textContent") == "live")
        wait_for("markers drawn", lambda: "of" in (cdp.js("document.querySelector('.views .dim span').textContent") or ""))
        seen = cdp.js("document.querySelector('.views .dim span').textContent")
        # A marker the input lacks (the built-in take loses one now and then) is drawn hollow in
        # red where it was last seen: red pixels in the front view, while the page says so.
        red = """(() => { const c = document.querySelector('canvas[data-view=front]');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
            for (let i = 0; i < d.length; i += 4) if (d[i] > 200 && d[i + 1] < 140 && d[i + 2] < 140) n++;
            return [n, document.querySelector('.views .dim span').textContent]; })()"""
        hollow = wait_for("a missing marker drawn hollow", lambda: (lambda r: r if r[0] > 0 and "missing" in r[1] else None)(cdp.js(red)), 20)

        # The bars and the markers move: two screenshots a second apart differ.
        rect = lambda sel: cdp.js(f"(() => {{ const r = document.querySelector('{sel}').getBoundingClientRect(); return {{x: r.x, y: r.y, width: r.width, height: r.height}}; }})()")
        bars_rect, front_rect = rect(".bars"), rect("canvas[data-view=front]")
        if bars_rect["height"] < 100 or front_rect["height"] < 100:
            fail(f"the bars ({bars_rect}) or the front view ({front_rect}) are not on the page")
        a_bars, a_front = cdp.shot(bars_rect), cdp.shot(front_rect)
        time.sleep(1.0)
        b_bars, b_front = cdp.shot(bars_rect), cdp.shot(front_rect)
        if a_bars == b_bars:
            fail("the bars did not move in a second")
        if a_front == b_front:
            fail("the front view of the markers did not move in a second")

        # The slider, one value at a time: a click at a point along it sets the daemon's
        # intensity to the slider's value, and the weights sent over OSC follow.
        slider = rect("input[data-control=intensity]")
        def click(frac):
            x = slider["x"] + 8 + frac * (slider["width"] - 16)
            y = slider["y"] + slider["height"] / 2
            for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
                cdp.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)
            return float(cdp.js("document.querySelector('input[data-control=intensity]').value"))
        # Until a control is moved, the slider follows the demo's own moving intensity.
        follow = []
        for _ in range(3):
            # The slider shows a frame at most a few tens of ms old: between the daemon's
            # intensity just before and just after it is read (the sweep moves up to 0.3/s).
            before = status(mon)["actors"][0]["intensity"]
            time.sleep(0.1)
            got = float(cdp.js("document.querySelector('input[data-control=intensity]').value"))
            after = status(mon)["actors"][0]["intensity"]
            follow.append((before, got, after))
            time.sleep(0.8)
        if len({g for _, g, _ in follow}) < 2 or any(
                not min(b, a) - 0.03 <= g <= max(b, a) + 0.03 for b, g, a in follow):
            fail(f"the slider does not follow the daemon's intensity (daemon before, slider, daemon after): {follow}")
        readings = []
        for frac in (0.0, 0.9, 0.3, 1.0, 0.0):
            v = click(frac)
            if abs(v - frac) > 0.03:
                fail(f"a click at {frac:.2f} along the slider set it to {v}")
            wait_for(f"the daemon's intensity to read {v:.2f}",
                     lambda: abs((status(mon)["actors"][0]["intensity"] or 0) - v) < 0.006, 5)
            time.sleep(0.3)  # the solve's filters settle
            t0 = time.time()
            time.sleep(1.5)
            readings.append((v, smile(osc.since(t0))))
        # The demo's own sweep has stopped: the intensity stays where the slider left it.
        time.sleep(1.0)
        still = status(mon)["actors"][0]["intensity"]
        if abs(still - readings[-1][0]) > 0.006:
            fail(f"the intensity moved to {still} after the slider set {readings[-1][0]}: the demo's sweep goes on")
        lo = [s for v, s in readings if v < 0.5]
        hi = [s for v, s in readings if v >= 0.5]
        if not min(hi) > max(lo) + 0.05:
            fail(f"the smile the daemon sends does not follow the slider: {readings}")
        said_takeover = said("the intensity is yours now")
        if not said_takeover:
            fail("the demo did not say that the intensity was handed over")

        if shot_path:
            time.sleep(1.0)
            click(0.8)  # the page as a user would see it mid-take
            time.sleep(2.5)
            full = cdp.js("(() => { const r = document.querySelector('section.actor').getBoundingClientRect(); return {x: 0, y: 0, width: 1500, height: Math.ceil(r.bottom + 12)}; })()")
            open(shot_path, "wb").write(cdp.shot(full))

        # Emotion buttons and calibrate act as OSC control does.
        emotions = cdp.js("[...document.querySelectorAll('button[data-emotion]')].map(b => b.dataset.emotion)")
        for e in [x for x in emotions if x != "happy"][:1] + ["happy"]:
            cdp.js(f"document.querySelector('button[data-emotion={e}]').click()")
            wait_for(f"the daemon's emotion to read {e}", lambda: status(mon)["actors"][0]["emotion"] == e, 5)
            wait_for(f"the {e} button lit", lambda: cdp.js(f"document.querySelector('button[data-emotion={e}]').classList.contains('on')"), 5)
        if status(mon)["actors"][0]["calibrated"]:
            fail("the demo's actor was calibrated before calibrate was pressed")
        cdp.js("document.querySelector('button[data-control=calibrate]').click()")
        wait_for("the daemon's calibration", lambda: status(mon)["actors"][0]["calibrated"], 5)
        wait_for("the page to say calibrated", lambda: "· calibrated" in cdp.js("document.querySelector('section.actor h2').textContent"), 5)


        # A monitor other machines reach: the page needs the token, and passes it on to /ws.
        tok_port = free_port(socket.SOCK_STREAM)
        cfg = os.path.join(work, "token.toml")
        with open(cfg, "w") as f:
            f.write('[input]\nbind = "127.0.0.1:0"\n[control]\nlisten = ""\n'
                    f'[output]\ntargets = ["127.0.0.1:{osc_port}"]\n[log]\nstatus_interval_s = 0.0\n'
                    f'[state]\nkeep = false\n[monitor]\nlisten = "0.0.0.0:{tok_port}"\ntoken = "s3cret"\n')
        tok_log = open(os.path.join(work, "token_daemon.log"), "w+")
        tokened = subprocess.Popen([binary, "serve", "--config", cfg], stderr=tok_log, stdout=subprocess.DEVNULL)
        try:
            wait_for("the tokened daemon's monitor", lambda: log_has(tok_log, f":{tok_port}/"), 60)
            tok = f"127.0.0.1:{tok_port}"
            cdp.call("Page.navigate", url=f"http://{tok}/")
            wait_for("the refusal without the token",
                     lambda: "bearer token" in (cdp.js("document.body ? document.body.innerText : ''") or ""))
            cdp.call("Page.navigate", url=f"http://{tok}/?token=s3cret")
            wait_for("the tokened page to go live over /ws",
                     lambda: cdp.js("document.getElementById('conn') && document.getElementById('conn').textContent") == "live"
                     and cdp.js("document.querySelectorAll('.bar').length") == 52)
        finally:
            tokened.terminate()
            tokened.wait(20)
        if not any(u.startswith(f"ws://{tok}/ws?token=s3cret") for u in cdp.requests()):
            fail("the tokened page did not open /ws with its token")

        # Nothing but the daemon's own address (the two daemons').
        reqs = cdp.requests()
        own = (f"http://{mon}/", f"ws://{mon}/", f"http://{tok}/", f"ws://{tok}/")
        other = [u for u in reqs if not u.startswith(own) and not u.startswith("data:")]
        if other:
            fail(f"the page asked for addresses other than the daemon's: {other}")
        if not any(u.startswith(f"ws://{mon}/ws") for u in reqs):
            fail(f"no WebSocket to the daemon in the request log: {reqs}")
        print(f"page_check: {len(names)} bars named as the VMC output; bars and markers moved in a second "
              f"({seen}; a missing marker drawn in {hollow[0]} red pixels: {hollow[1]}); slider {', '.join(f'{v:.2f} -> smile {s:.3f}' for v, s in readings)}; emotion buttons and "
              f"calibrate acted; off loopback the page needs ?token= and passes it to /ws; {len(reqs)} requests, all to {mon} or {tok}")
    finally:
        if browser:
            browser.terminate()
            try:
                browser.wait(10)
            except subprocess.TimeoutExpired:
                browser.kill()
        demo.terminate()
        try:
            demo.wait(20)
        except subprocess.TimeoutExpired:
            demo.kill()
        osc.running = False
        shutil.rmtree(profile, ignore_errors=True)


if __name__ == "__main__":
    main()
