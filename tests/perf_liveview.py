"""Benchmark: how far the live Rerun viewer falls behind the bench, and how much it slows the run.

    python tests/perf_liveview.py [--procedure eccentric-load] [--setups none,serve,browser] [--repeats 1] [--before]
                                  [--browser-size 1600x1000] [--set KEY=VALUE ...] [--verbose]

Each set-up runs ``maglev-bench run PROCEDURE`` (level ``sil`` over the hub, lockstep) in a subprocess:

* ``none``: no viewer (``telemetry.viewer = none``);
* ``serve``: the served viewer (gRPC + web viewer on 127.0.0.1) with a gRPC client reading its stream back
  (the viewer binary's ``--save``, loopback, into a file read every 1 s): what the stream delivers;
* ``browser``: the served viewer with the web viewer open in headless Chromium (``tests/browser_cdp.py``,
  WebGL on SwiftShader: every frame is drawn on the CPU, and the viewer ingests only a bounded share of
  each frame, so on a loaded 2-core machine its frame rate, not the stream, sets how far it falls behind).

While it runs, one Zenoh client session polls the bench's ``bench/status`` every 0.2 s: (wall time, bench
time) pairs give the run's speed (bench seconds per wall second between the first and the last 2 s of the
hover, start-up and tear-down excluded: a linear fit). With the browser, the page's ``viewer_state()`` (the
Viewer Control API's encoded ``GetStateResponse``) is read every 0.5 s: its ``bench_time`` timeline holds
the latest bench time the viewer has ingested (it follows a live stream); with the read-back, the largest
``bench_time`` in the file. The **latency** of a reading is the
wall time since the bench was at that bench time (interpolated in the status pairs): how old what the
operator sees is. Printed: speed per set-up, latency p50 / p90 / max over the run, the wall time the
viewer needed after the run's end to show its last sample (negative: it had it before the run's end line),
and the CPU per control period of the recorder process (``DIR/recorder_cpu.json``, from its first period)
and of the viewer process (from /proc, sampled every 0.2 s while it runs) and of the browser's processes
(its process group, until the run's end; also split by Chromium process type: ``gpu-process`` is the
software rasterizer's share, ``renderer`` the page's, where the viewer's wasm runs), in us: robust to the
machine's load, unlike the speed; and the page's frame rate during the run (requestAnimationFrame
callbacks per second; the viewer ingests a bounded share of its stream per frame, so the frame rate sets
the lag). ``--browser-size WxH`` sets the window (fewer pixels, less rasterizing).

Error sources: the status poll's own round trip (a few ms), the 0.5 s viewer poll (a latency reading is
exact at its instant), the viewer's time cursor granularity (its latest ingested sample: the live stream's
decimation step, 10-20 ms). The machine is shared: compare set-ups measured back to back.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))     # (run as a script: tests/ is a package)

from bench.command_plane import BenchClient
from bench.config import load_config
from bench.telemetry import free_port
from tests.browser_cdp import Browser


def _varint(b: bytes, i: int) -> tuple[int, int]:
    x = shift = 0
    while True:
        c = b[i]
        i += 1
        x |= (c & 0x7F) << shift
        shift += 7
        if c < 0x80:
            return x, i


def parse_protobuf(b: bytes) -> dict[int, list[Any]]:
    """A protobuf message without its schema: field number -> values (printable byte strings as str,
    other length-delimited fields parsed as messages where they parse)."""
    out: dict[int, list[Any]] = {}
    i = 0
    while i < len(b):
        key, i = _varint(b, i)
        field, wire = key >> 3, key & 7
        v: Any
        if wire == 0:
            v, i = _varint(b, i)
        elif wire == 1:
            v, i = int.from_bytes(b[i:i + 8], "little"), i + 8
        elif wire == 5:
            v, i = int.from_bytes(b[i:i + 4], "little"), i + 4
        elif wire == 2:
            n, i = _varint(b, i)
            raw, i = b[i:i + n], i + n
            try:
                v = raw.decode()
                if not v.isprintable():
                    raise ValueError
            except ValueError:
                try:
                    v = parse_protobuf(raw)
                except (IndexError, ValueError):
                    v = raw
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(field, []).append(v)
    return out


def viewer_time_s(state: bytes, timeline: str = "bench_time") -> float | None:
    """The latest time on ``timeline`` in a ``GetStateResponse`` (None before the recording arrived): the
    largest nanosecond value in any submessage that names the timeline."""
    best: int | None = None

    def ints(node: Any) -> list[int]:
        if isinstance(node, int):
            return [node]
        if isinstance(node, dict):
            return [x for vs in node.values() for v in vs for x in ints(v)]
        return []

    def walk(node: Any) -> None:
        nonlocal best
        if not isinstance(node, dict):
            return
        names = [v for vs in node.values() for v in vs if isinstance(v, dict) and timeline in v.get(1, [])]
        if names:
            for f, vs in node.items():
                if f not in (1, 2):
                    for v in vs:
                        for x in ints(v):
                            best = x if best is None else max(best, x)
        for vs in node.values():
            for v in vs:
                walk(v)

    try:
        walk(parse_protobuf(state))
    except (IndexError, ValueError):
        return None
    return None if best is None else best * 1e-9


def _interp_wall(pairs: list[tuple[float, float]], bench_t: float) -> float | None:
    """The wall time at which the bench was at ``bench_t`` (pairs of (wall, bench time), in order)."""
    for (w0, b0), (w1, b1) in itertools.pairwise(pairs):
        if b0 <= bench_t <= b1:
            return w0 if b1 == b0 else w0 + (w1 - w0) * (bench_t - b0) / (b1 - b0)
    return None


def _fit_speed(pairs: list[tuple[float, float]]) -> float:
    """Bench seconds per wall second (least squares) over the pairs while bench time advanced, the first and
    the last 2 s of bench time left out."""
    moving = [(w, b) for w, b in pairs if b > 0]
    if len(moving) < 3:
        return float("nan")
    b_lo, b_hi = moving[0][1] + 2.0, moving[-1][1] - 2.0
    sel = [(w, b) for w, b in moving if b_lo <= b <= b_hi] or moving
    mw, mb = statistics.fmean(w for w, _ in sel), statistics.fmean(b for _, b in sel)
    den = sum((w - mw) ** 2 for w, _ in sel)
    return sum((w - mw) * (b - mb) for w, b in sel) / den if den > 0 else float("nan")


def latest_bench_time(rrd: Path) -> float | None:
    """The largest ``bench_time`` in an .rrd that is still being written (Rerun's reader scans it)."""
    import warnings

    from rerun.chunk import RrdReader

    best = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")       # (no footer yet: "legacy format", a whole-file scan)
        try:
            for chunk in RrdReader(str(rrd)).stream():
                if chunk.is_static or "bench_time" not in chunk.timeline_names or chunk.num_rows == 0:
                    continue
                col = chunk.to_record_batch().column("bench_time")
                t = max(v.value for v in col if v.is_valid) * 1e-9
                best = t if best is None else max(best, t)
        except Exception:
            return best
    return best


def run_once(procedure: str, setup: str, extra: list[str], linger_key: bool = True,
             size: tuple[int, int] = (1600, 1000)) -> dict[str, Any]:
    grpc, web = free_port(), free_port()
    viewer = "none" if setup == "none" else "serve"
    out = Path(tempfile.mkdtemp(prefix=f"perf-liveview-{setup}-")) / "run"
    linger = ["--set", "telemetry.viewer_linger_s=-1"] if linger_key else []
    argv = [sys.executable, "-m", "bench.cli", "run", procedure, "--out", str(out), "--quiet", "--no-figures",
            "--set", f"telemetry.viewer={viewer}", "--set", f"telemetry.viewer_port={grpc}",
            "--set", f"telemetry.web_viewer_port={web}", *linger, *(a for kv in extra for a in ("--set", kv))]
    t_start = time.monotonic()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    status: list[tuple[float, float]] = []
    seen: list[tuple[float, float]] = []
    done = threading.Event()        # the bench stopped (the viewer, if any, lingers until we are done with it)
    errors: list[str] = []
    lines: list[str] = []
    t_end_holder = [float("inf")]
    viewer_cpu = [float("nan")]
    browser_cpu = [float("nan")]
    browser_split: dict[str, float] = {}
    fps = [float("nan")]

    def read_output() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip())
            if line.startswith(f"{procedure}:"):
                t_end_holder[0] = time.monotonic()
                done.set()
        done.set()

    def poll_status() -> None:
        tj = out / "telemetry.json"
        while not tj.exists() and proc.poll() is None:
            time.sleep(0.05)
        if proc.poll() is not None:
            return
        ep = json.loads(tj.read_text())["endpoint"]
        tcfg = load_config().telemetry
        with BenchClient(tcfg, ep) as client:
            while not done.is_set():
                with contextlib.suppress(Exception):
                    t = float(client.status(timeout_s=2.0)["t_s"])
                    status.append((time.monotonic(), t))
                cpu = _viewer_cpu_s(grpc)
                if cpu is not None:
                    viewer_cpu[0] = cpu
                time.sleep(0.2)

    def viewer_up() -> bool:
        """Until the served viewer's gRPC and web ports accept connections (the command's own, or the one
        the recorder starts in the code before)."""
        while proc.poll() is None:
            ok = True
            for port in (grpc, web):
                try:
                    socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                except OSError:
                    ok = False
            if ok:
                return True
            time.sleep(0.05)
        return False

    def read_back() -> None:
        """A gRPC client of the served viewer that writes what it receives to a file (the viewer binary's
        own ``--save``, bound to loopback on a free port): what the stream delivers, no rendering."""
        from bench.recorder import _rerun_cli, analytics_off_env

        if not viewer_up():
            return
        saved = out.parent / "read-back.rrd"
        saver = subprocess.Popen([_rerun_cli(), "--bind", "127.0.0.1", "--port", str(free_port()), "--save",
                                  str(saved), f"rerun+http://127.0.0.1:{grpc}/proxy"], env=analytics_off_env(),
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            poll_until_caught_up(lambda: latest_bench_time(saved) if saved.exists() else None, 1.0)
        finally:
            saver.terminate()
            saver.wait(10)

    def poll_until_caught_up(read: Any, every_s: float) -> None:
        last_new = time.monotonic()
        while True:
            vt = read()
            if vt is not None:
                if not seen or vt > seen[-1][1]:
                    last_new = time.monotonic()
                seen.append((time.monotonic(), vt))
            if done.is_set() and status and vt is not None and vt >= status[-1][1] - 0.1:
                break
            now = time.monotonic()
            if done.is_set() and (now - max(last_new, t_end_holder[0]) > 20 * every_s or now > t_end_holder[0] + 300):
                break       # (nothing new for 20 readings after the run: the viewer has all it will get)
            time.sleep(every_s)

    def watch_viewer() -> None:
        url = (f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy")
        if not viewer_up():
            return
        try:
            with Browser.start(timeout_s=60, width=size[0], height=size[1], webgl=True) as browser:
                b = browser.open(url, width=size[0], height=size[1], timeout_s=60)
                b.wait_for("!!window._handle", 180)
                group = browser.proc.pid

                b.evaluate("window.__frames = 0; (function tick() { window.__frames++; "
                           "requestAnimationFrame(tick); })(); 0")
                frames: list[tuple[float, float]] = []

                def read() -> float | None:
                    if not done.is_set():
                        split = _group_cpu_s(group)      # (until the run's end)
                        browser_cpu[0] = sum(split.values())
                        browser_split.clear()
                        browser_split.update(split)
                        frames.append((time.monotonic(), float(b.evaluate("window.__frames"))))
                        if len(frames) > 1:
                            fps[0] = (frames[-1][1] - frames[0][1]) / (frames[-1][0] - frames[0][0])
                    return viewer_time_s(bytes(b.evaluate("Array.from(window._handle.viewer_state())")))

                poll_until_caught_up(read, 0.5)
                b.screenshot(out.parent / "browser.png", full_page=False)
        except Exception as exc:
            errors.append(f"browser: {type(exc).__name__}: {exc}")

    reader = threading.Thread(target=read_output, daemon=True)
    reader.start()
    threads = [threading.Thread(target=poll_status, daemon=True)]
    if setup == "browser":
        threads.append(threading.Thread(target=watch_viewer, daemon=True))
    elif setup == "serve":
        threads.append(threading.Thread(target=read_back, daemon=True))
    for th in threads:
        th.start()
    done.wait()
    for th in threads:
        th.join(400)
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)      # the lingering viewer: Ctrl-C ends it
    proc.wait(60)
    reader.join(10)
    t_end = t_end_holder[0]
    text = "\n".join(lines)
    lat = [w - wb for w, vt in seen if (wb := _interp_wall(status, vt)) is not None]
    catch_up = None
    if seen and status:
        last_bench = status[-1][1]
        caught = [w for w, vt in seen if vt >= last_bench - 0.1]
        catch_up = (caught[0] - t_end) if caught else None
    rec_cpu = float("nan")
    with contextlib.suppress(OSError, ValueError, TypeError, ZeroDivisionError):
        rc = json.loads((out / "recorder_cpu.json").read_text())
        rec_cpu = rc["cpu_running_s"] / rc["periods"] * 1e6
    periods = status[-1][1] * 1000 if status else float("nan")
    return {"setup": setup, "wall_s": t_end - t_start, "recorder_us": rec_cpu,
            "viewer_us": viewer_cpu[0] / periods * 1e6 if periods else float("nan"),
            "browser_us": browser_cpu[0] / periods * 1e6 if periods else float("nan"), "fps": fps[0],
            "browser_split_us": {k: v / periods * 1e6 for k, v in browser_split.items()} if periods else {},
            "speed": _fit_speed(status),
            "bench_end_s": status[-1][1] if status else float("nan"), "latency": lat, "catch_up_s": catch_up,
            "outcome": next((ln for ln in text.splitlines() if ln.startswith(f"{procedure}:")), text[-300:]),
            "errors": errors, "load": os.getloadavg()[0], "seen": [(w - t_start, vt) for w, vt in seen],
            "status": [(w - t_start, b) for w, b in status]}


def _viewer_cpu_s(grpc_port: int) -> float | None:
    """CPU seconds (user + system) the viewer process serving ``grpc_port`` has used so far (found by its
    command line in /proc), or None while there is none."""
    tick = os.sysconf("SC_CLK_TCK")
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
            if b"--serve-web" not in argv or str(grpc_port).encode() not in argv:
                continue
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / tick
        except (OSError, IndexError, ValueError):
            continue
    return None


def _group_cpu_s(pgid: int) -> dict[str, float]:
    """CPU seconds used so far by the processes of a process group (the browser and its helpers), by
    Chromium process type (``--type=renderer``: the page, where the viewer's wasm runs; ``gpu-process``:
    WebGL, here SwiftShader drawing on the CPU what a GPU would; ``browser``: the main process)."""
    tick = os.sysconf("SC_CLK_TCK")
    total: dict[str, float] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
                if int(fields[2]) == pgid:
                    argv = (d / "cmdline").read_bytes().replace(b"\0", b" ").split()   # (retitled)
                    kind = next((a[7:].decode() for a in argv if a.startswith(b"--type=")), "browser")
                    total[kind] = total.get(kind, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return total


def _q(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * (len(xs) - 1) + 0.5))]


def _window_size(text: str) -> tuple[int, int]:
    """``WxH`` in pixels, each 100..8000."""
    w, sep, h = text.partition("x")
    if sep and w.isdigit() and h.isdigit() and 100 <= int(w) <= 8000 and 100 <= int(h) <= 8000:
        return int(w), int(h)
    raise argparse.ArgumentTypeError(f"{text!r}: expected WIDTHxHEIGHT in pixels, each 100..8000, e.g. 1600x1000")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--procedure", default="eccentric-load")
    ap.add_argument("--setups", default="none,serve,browser")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--before", action="store_true",
                    help="the code before the served viewer lingered (no telemetry.viewer_linger_s key)")
    ap.add_argument("--verbose", action="store_true", help="also every viewer reading (wall s, viewer bench s)")
    ap.add_argument("--browser-size", default=(1600, 1000), type=_window_size, metavar="WxH",
                    help="the browser's window [px] (default 1600x1000)")
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    setups = args.setups.split(",")
    size: tuple[int, int] = args.browser_size
    print(f"{'set-up':<8} {'speed':>6} {'wall':>7} {'lat p50':>8} {'p90':>7} {'max':>7} {'after end':>9} "
          f"{'rec us':>7} {'view us':>7} {'browser us':>10} {'fps':>5} {'load':>5}  outcome")
    for _ in range(args.repeats):
        for setup in setups:
            r = run_once(args.procedure, setup, args.extra, linger_key=not args.before, size=size)
            lat = r["latency"]
            after = "-" if r["catch_up_s"] is None else f"{r['catch_up_s']:.1f} s"
            lat_txt = (f"{_q(lat, 0.5):6.2f} s {_q(lat, 0.9):5.2f} s {max(lat):5.2f} s" if lat else
                       f"{'-':>8} {'-':>7} {'-':>7}")
            print(f"{setup:<8} {r['speed']:5.2f}x {r['wall_s']:6.1f}s {lat_txt} {after:>9} {r['recorder_us']:7.0f} "
                  f"{r['viewer_us']:7.0f} {r['browser_us']:10.0f} {r['fps']:5.1f} {r['load']:5.1f}  "
                  f"{r['outcome']}", flush=True)
            if args.verbose:
                print("  viewer (wall s since start, bench s):", " ".join(f"{w:.1f}:{v:.2f}" for w, v in r["seen"]))
                print("  bench  (wall s since start, bench s):",
                      " ".join(f"{w:.1f}:{v:.2f}" for w, v in r["status"][::10]))
            if r["browser_split_us"]:
                print("  browser us per period by process:",
                      ", ".join(f"{k} {v:.0f}" for k, v in sorted(r["browser_split_us"].items())))
            for e in r["errors"]:
                print(f"  {e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
