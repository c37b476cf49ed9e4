"""`make bench` (see run.py)."""


def peak_rss_mb() -> float:
    """This process's peak resident memory (VmHWM). Not getrusage's ru_maxrss: on Linux that
    carries the parent's peak over fork and exec, so a child of the big benchmark process
    reported the parent's, and an in-process measurement reports everything run before it."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status")
