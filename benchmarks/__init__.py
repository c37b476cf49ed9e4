"""`make bench` (see run.py)."""

import json
import subprocess
import sys


def peak_rss_mb() -> float:
    """This process's peak resident memory (VmHWM). Not getrusage's ru_maxrss: on Linux that
    carries the parent's peak over fork and exec, so a child of the big benchmark process
    reported the parent's, and an in-process measurement reports everything run before it."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def in_child(code: str, *args: str) -> dict:
    """Run ``code`` in a fresh Python process (nothing of this benchmark's own state: its threads,
    its memory, its peak) with ``args`` as sys.argv[1:]; the JSON it prints last."""
    r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])
