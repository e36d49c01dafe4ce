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
