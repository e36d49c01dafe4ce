"""What the probe scripts share (scripts/probe-*): a fresh `flowdepth serve` on a local port,
ready before it is used, a REST estimate, the bundled KITTI window's frames as a request
holds them, and the server's peak resident memory. Standard library only; Linux for
`peak_mib` (reads /proc)."""
import base64
import json
import pathlib
import subprocess
import time
import urllib.error
import urllib.request

ROOT = pathlib.Path(__file__).resolve().parent.parent


def start(binary, port, *flags):
    """`binary serve --listen 127.0.0.1:port flags...`, once /readyz answers (at most 120 s)."""
    server = subprocess.Popen([binary, "serve", "--listen", f"127.0.0.1:{port}", *flags], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    started = time.monotonic()
    while time.monotonic() - started < 120:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2):
                return server
        except (urllib.error.URLError, ConnectionError):
            time.sleep(0.1)
    server.kill()
    raise RuntimeError("the server did not become ready in 120 s")


def stop(server):
    server.kill()
    server.wait()


def status_mib(pid, key):
    """A memory line of the process's /proc status (VmHWM: its peak resident memory, VmRSS:
    its resident memory now), MiB; None once the process has gone (its status then has no
    such line, or is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return next((int(line.split()[1]) / 1024 for line in f if line.startswith(f"{key}:")), None)
    except FileNotFoundError:
        return None


def peak_mib(pid):
    """The process's peak resident memory (VmHWM), MiB."""
    mib = status_mib(pid, "VmHWM")
    if mib is None:
        raise RuntimeError("no VmHWM")
    return mib


def post(port, body, content_type="application/json"):
    """The answer's status and message head, and the seconds it took."""
    request = urllib.request.Request(f"http://127.0.0.1:{port}/v1/estimate", body, {"Content-Type": content_type})
    started = time.time()
    try:
        with urllib.request.urlopen(request, timeout=300) as r:
            answer = f"{r.status}"
    except urllib.error.HTTPError as e:
        answer = f"{e.code} {e.read().decode()[:120]}"
    return answer, time.time() - started


def kitti_frames():
    """The frames of samples/kitti_odometry/window.json, images base64 (a REST request's)."""
    window = ROOT / "samples/kitti_odometry"
    return [
        {"name": f["name"], "image": {"data": base64.b64encode((window / f["image"]).read_bytes()).decode()}, "intrinsics": f["intrinsics"], "c2w": f["c2w"]}
        for f in json.loads((window / "window.json").read_text())["frames"]
    ]
