"""What the probe scripts share (scripts/probe-*): a fresh `flowdepth serve` on a local port,
ready before it is used, and its peak resident memory. Standard library only; Linux for
`peak_mib` (reads /proc)."""
import subprocess
import time
import urllib.error
import urllib.request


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


def peak_mib(pid):
    """The process's peak resident memory (VmHWM), MiB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM")
